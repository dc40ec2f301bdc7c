"""The console model and the simulator as a real process, over real zenoh on loopback."""

import os
import re
import signal
import subprocess
import sys
import time

import psutil
import pytest
import zenoh

from console import commands as c
from console.simproc import free_port
from console.wire import protocol as p
from console.wire.zenoh_config import session_config
from tests.helpers import RawPeer, SimProcess, make_model, ready_model, run_for, wait_for

pytestmark = pytest.mark.system


def test_hold_to_jog_moves_and_release_stops(sim):
    m = ready_model(sim)
    try:
        start = m.axes["axial"].measured
        m.submit(c.JogPress("axial", 1))
        run_for(m, 1.0)  # the finger stays down for a second
        m.submit(c.JogRelease("axial", 1))
        wait_for(m, lambda: m.state == "READY" and abs(m.axes["axial"].velocity) < 1e-9, 3, "stopped")
        moved = m.axes["axial"].measured - start
        expected = m.limits["axial"].max_speed * m.cfg.speed_presets["normal"]
        assert 0.7 * expected < moved < 1.2 * expected
        at_rest = m.axes["axial"].measured
        run_for(m, 0.3)
        assert m.axes["axial"].measured == at_rest
        assert m.round_trip_ms is not None and m.round_trip_ms < 100
    finally:
        m.close()


def test_two_axes_jog_together(sim):
    m = ready_model(sim)
    try:
        m.submit(c.JogPress("axial", 1))
        m.submit(c.JogPress("forceps", 1))
        wait_for(m, lambda: m.axes["axial"].measured > 3 and m.axes["forceps"].measured > 3, 3, "both moving")
        m.submit(c.JogRelease("forceps", 1))
        wait_for(m, lambda: abs(m.axes["forceps"].velocity) < 1e-9, 2, "forceps stopped")
        assert abs(m.axes["axial"].velocity) > 1.0, "the other finger still jogs"
        m.submit(c.JogRelease("axial", 1))
        wait_for(m, lambda: m.state == "READY", 2)
    finally:
        m.close()


def test_estop_latches_and_reset_clears(sim):
    m = ready_model(sim)
    try:
        m.submit(c.JogPress("rotation", 1))
        wait_for(m, lambda: m.state == "MOVING", 2)
        m.submit(c.RequestAction(p.ActionName.ESTOP))
        wait_for(m, lambda: m.state == "ESTOP", 1, "ESTOP")
        assert not m.permission("jog") and m.held() == set()
        wait_for(m, lambda: abs(m.axes["rotation"].velocity) < 1e-9, 2, "stopped")
        held = m.axes["rotation"].measured
        m.submit(c.JogPress("rotation", 1))  # refused by the model
        run_for(m, 0.3)
        assert m.axes["rotation"].measured == held and m.state == "ESTOP"
        assert not m.permission("enable")
        m.submit(c.RequestAction(p.ActionName.RESET))
        wait_for(m, lambda: m.state == "DISABLED", 2, "DISABLED after reset")
        m.submit(c.RequestAction(p.ActionName.ENABLE))
        wait_for(m, lambda: m.state == "READY", 2, "READY")
    finally:
        m.close()


def test_the_estop_waits_behind_no_pending_request(sim):
    """The console's link has requests pending on a responder that never answers (both request threads
    busy for their 5 s timeout, a third queued), and the operator touches E-STOP."""
    tap = f"tcp/127.0.0.1:{free_port()}"
    staller = zenoh.open(session_config(listen=[tap]))  # the console connects to it as well
    unanswered = []  # a query kept and never replied to: the asker waits for its timeout
    slow = f"{p.Keys(sim.robot_id).prefix}/slow"
    hang = staller.declare_queryable(slow, unanswered.append)
    m = ready_model(sim, (tap,), master_id="holder", request_timeout_s=5.0)
    try:
        m.submit(c.JogPress("axial", 1))
        wait_for(m, lambda: m.state == "MOVING", 3, "moving")
        for _ in range(3):
            m.link.request(slow, None, m.cfg.request_timeout_s, lambda payload, error: None)
        m.submit(c.RequestAction(p.ActionName.ESTOP))
        seen = wait_for(m, lambda: m.state == "ESTOP", 2, "ESTOP")
        assert seen < 2.5, f"ESTOP shown {seen:.2f} s after the touch: behind the pending requests (5 s)"
        wait_for(m, lambda: not m._estop.pending, 2, "the repeats stopped once the status showed it")
        sent = m._estop.sent
        run_for(m, 0.2)
        assert m._estop.sent == sent and not m._estop.unconfirmed
    finally:
        unanswered.clear()
        hang.undeclare()
        staller.close()
        m.close()


def test_a_stalled_gui_keeps_no_axis_moving_beyond_the_jog_validity(sim, caplog):
    watcher = RawPeer(sim, "watcher")
    m = ready_model(sim)
    try:
        m.submit(c.JogPress("rotation", 1))
        run_for(m, 0.5)
        assert m.state == "MOVING"
        last_poll_wall = time.time() - (time.monotonic() - m._last_poll)
        time.sleep(0.6)  # the GUI thread stops polling, the finger stays down
        jog = m.last_jog  # the newest jog the refresh thread sent meanwhile
        acts_until = jog.header.sent + jog.header.validity_ms * 1e-3
        assert acts_until <= last_poll_wall + m.cfg.jog_validity_ms * 1e-3 + 0.005, \
            f"a jog acts {1e3 * (acts_until - last_poll_wall):.0f} ms after the GUI's last poll"
        watcher.wait(lambda: watcher.latest_status().state == "PROTECTIVE_STOP", 3, "the heartbeats stopped too")
        latched = next(t for t, st in watcher.status if st.state == "PROTECTIVE_STOP")
        assert latched - m._last_poll >= m.cfg.gui_stall_ms * 1e-3, "the heartbeats went on until the stall limit"
        watcher.wait(lambda: abs(watcher.latest_joints().axes[1].velocity) < 1e-9, 2, "rotation stopped")
        stalls = [r.getMessage() for r in caplog.records if "GUI thread stalled" in r.getMessage()]
        assert len(stalls) == 1 and "in test_a_stalled_gui_keeps_no_axis_moving" in stalls[0], \
            "the log says where the GUI thread was held up"
    finally:
        watcher.close()
        m.close()


def test_heartbeat_loss_trips_a_protective_stop(sim):
    """The watchdog works; its delay (100 ms + a loop tick) is a figure of the bench, not a bound here."""
    peer = RawPeer(sim, "hb-master")
    peer.announce()
    try:
        peer.wait(lambda: peer.latest_status() is not None, 10, "status")
        assert peer.action(p.ActionName.TAKE_CONTROL).ok
        assert peer.action(p.ActionName.ENABLE).ok
        last_hb = 0.0
        for _ in range(25):  # 0.5 s of heartbeats at 50 Hz
            peer.heartbeat()
            last_hb = time.monotonic()
            time.sleep(0.02)
        assert peer.latest_status().state == "READY"
        peer.wait(lambda: peer.latest_status().state == "PROTECTIVE_STOP", 2, "protective stop")
        tripped = next(t for t, s in peer.status if s.state == "PROTECTIVE_STOP")
        assert tripped - last_hb <= 1.0, f"protective stop {1e3 * (tripped - last_hb):.0f} ms after last heartbeat"
        assert "no heartbeat from hb-master" in peer.latest_status().reason
    finally:
        peer.close()


def test_frozen_console_stops_its_heartbeats_and_the_robot(capfd, robot_id):
    sim = SimProcess(robot_id)
    sim.start()  # its stderr into capfd
    m = ready_model(sim, gui_stall_ms=150.0)
    try:
        time.sleep(0.6)  # the GUI thread stops polling: the ticker goes silent, the slave stops
        wait_for(m, lambda: m.state == "PROTECTIVE_STOP", 2)
        assert "no heartbeat" in m.status.reason
        beats = m.heartbeats.beats
        wait_for(m, lambda: m.heartbeats.beats > beats + 5, 5, "the heartbeats again")  # polled: it thawed
    finally:
        m.close()
        sim.stop()
    # The simulator's log tells a silent console from a slow link: the keeper's next heartbeat (the
    # next sequence number) was sent late, and arrived at once.
    log = capfd.readouterr().err
    stop = re.search(r"watchdog: no heartbeat from \S+ for \d+ ms; the last heartbeat heard \(seq (\d+)\) "
                     r"arrived \d+ ms before this loop pass, ([\d.]+) ms after it was sent", log)
    assert stop, log
    nxt = re.search(r"watchdog: the next heartbeat \(seq (\d+), after seq (\d+)\) was sent (\d+) ms "
                    r"after it and arrived \d+ ms after the stop, ([\d.]+) ms after it was sent", log)
    assert nxt and int(nxt[1]) > int(stop[1]) and nxt[2] == stop[1], log
    assert log.count("watchdog: no heartbeat") == 1 and log.count("watchdog: the next") == 1, log  # once a stop
    assert int(nxt[3]) >= 400 and float(nxt[4]) < 50 and float(stop[2]) < 50, log


def _busy_gui_thread(m, starved: bool) -> dict:
    """Poll once from a thread of its own (the GUI thread from then on), then keep it busy without
    polling: hashing, which leaves the GIL to the link's threads. `starved`: for 0.6 s the thread is
    runnable but all but never runs (SCHED_IDLE, pinned to CPU 0 beside a burner there: a busy
    machine, for this thread alone); then it is given back its CPUs and stops. Otherwise it runs until
    its own CPU time passes twice gui_stall_ms (a console busy in its own work) or, should a busy
    machine hold it back that long, past the wall limit."""
    import hashlib
    import threading

    from console.wire.heartbeat import STALL_WALL_FACTOR

    stall_s = m.cfg.gui_stall_ms * 1e-3
    block = bytes(16 << 20)  # tens of ms a hash without the GIL: starved, the thread holds no lock
    spun, pinned, released = {}, threading.Event(), threading.Event()

    def gui():
        m.poll()
        t0, cpu0 = time.monotonic(), time.thread_time()
        if starved:
            spun["tid"] = threading.get_native_id()
            os.sched_setaffinity(0, {0})
            pinned.set()
        while not (released.is_set() if starved else (time.thread_time() - cpu0 > 2 * stall_s or
                                                          time.monotonic() - t0 > 1.2 * STALL_WALL_FACTOR * stall_s)):
            hashlib.sha256(block).digest()
        spun.update(wall=time.monotonic() - t0, cpu=time.thread_time() - cpu0)

    burner = None
    if starved:
        burner = subprocess.Popen([sys.executable, "-c", "import os\nos.sched_setaffinity(0, {0})\n"
                                   "print(flush=True)\nwhile True: pass"], stdout=subprocess.PIPE)
        burner.stdout.readline()  # spinning on CPU 0
    thread = threading.Thread(target=gui)
    thread.start()
    try:
        if starved:
            assert pinned.wait(5)
            time.sleep(0.005)  # into a hash
            os.sched_setscheduler(spun["tid"], os.SCHED_IDLE, os.sched_param(0))
            time.sleep(0.6)
    finally:
        if starved:
            burner.kill()
            burner.wait()
            if "tid" in spun:
                os.sched_setscheduler(spun["tid"], os.SCHED_OTHER, os.sched_param(0))
                os.sched_setaffinity(spun["tid"], os.sched_getaffinity(0))
            released.set()
        thread.join()
    return spun


@pytest.mark.skipif(not sys.platform.startswith("linux") or os.geteuid() != 0,
                    reason="Linux reports a thread's scheduling; giving a thread back its CPUs needs root (as in CI)")
def test_a_busy_machine_is_not_a_frozen_console(sim):
    m = ready_model(sim)
    try:
        spun = _busy_gui_thread(m, starved=True)
        assert spun["wall"] > 0.6 and spun["cpu"] < 0.15, f"the thread was not held back: {spun}"
        run_for(m, 0.5)  # the slave's status after the silence
        assert m.state == "READY" and m.stalls == 0, (m.state, m.status.reason, m.stalls, spun)
        # A console busy in its own work for as long is frozen to the robot
        spun = _busy_gui_thread(m, starved=False)
        wait_for(m, lambda: m.state == "PROTECTIVE_STOP", 2, f"a protective stop after {spun}")
        assert "no heartbeat" in m.status.reason and m.stalls == 1
    finally:
        m.close()


def test_a_keeper_held_up_is_covered_by_the_other(sim):
    """A CPU taken away for a while (a hypervisor took one of this machine's for 100 ms at a time) holds up
    the keeper whose timer waits on it: the other keeper, on a CPU of its own, keeps the robot enabled.
    Held up here by SIGSTOP, one keeper and then the other; both held up, the robot stops."""
    m = ready_model(sim)
    try:
        pids = m.heartbeats.pids
        assert len({frozenset(os.sched_getaffinity(pid)) for pid in pids}) == len(pids) == 2, "a CPU each"
        for held in (pids[:1], pids[1:], pids):
            beats = m.heartbeats.beats
            for pid in held:
                os.kill(pid, signal.SIGSTOP)
            try:
                run_for(m, 0.4)  # four watchdogs
                sent = m.heartbeats.beats - beats
            finally:
                for pid in held:
                    os.kill(pid, signal.SIGCONT)
            if held != pids:
                assert m.state == "READY" and sent >= 8, (m.state, m.status.reason, sent)
        wait_for(m, lambda: m.state == "PROTECTIVE_STOP", 2, "a protective stop")
        assert "no heartbeat" in m.status.reason and m.stalls == 0
    finally:
        m.close()


def test_the_simulators_loop_and_zenoh_threads_share_one_cpu_and_its_models_keep_all(sim):
    """A CPU taken away must hold up the slave's loop together with its receipt of heartbeats (the loop,
    seeing it was held up, then knows it could not listen); the models' processes (the camera renders
    on two threads) keep every CPU."""
    m = ready_model(sim)  # the simulator is up and has spoken zenoh: all its threads exist
    try:
        pid, allowed = sim.proc.pid, os.sched_getaffinity(0)
        threads = os.listdir(f"/proc/{pid}/task")
        held = {tid: frozenset(os.sched_getaffinity(int(tid))) for tid in threads}
        assert len(threads) > 5 and set(held.values()) == {frozenset({max(allowed)})}, held
        children = [int(c) for t in threads for c in open(f"/proc/{pid}/task/{t}/children").read().split()]
        assert len(children) >= 3, children  # tip model, camera, EM tracker
        for child in children:
            assert os.sched_getaffinity(child) == allowed, child
        run_for(m, 0.5)
        assert m.state == "READY", m.status.reason
    finally:
        m.close()


def test_killed_simulator_shows_disconnected_and_reconnects(sim):
    observer = RawPeer(sim, "observer")  # opened first: while it opens nobody polls the console's model
    m = ready_model(sim)
    try:
        m.submit(c.JogPress("axial", 1))
        sim.kill()
        seen = wait_for(m, lambda: not m.connected, 0.5, "disconnected")
        assert not m.permission("jog") and m.held() == set(), "jogging disabled"
        assert m.state == "OFFLINE" and seen < 2.0
        wait_for(m, lambda: not m.slave_alive, 2, "the robot's liveliness token gone")
        assert m.status is None and m.info is None, "what a vanished robot said is not kept for its successor"
        restarted = SimProcess(sim.robot_id, port=sim.port)
        restarted.start()
        try:
            observer.status.clear()
            observer.wait(lambda: observer.latest_status() is not None, 10, "restarted slave publishing")
            slave_up = observer.status[0][0]
            wait_for(m, lambda: m.connected and m.has_control, 5, "reconnected")
            assert time.monotonic() - slave_up < 2.0, "reconnected soon after the slave came back (the bench times it)"
            assert m.state == "DISABLED", "a restarted robot starts disabled"
        finally:
            restarted.stop()
    finally:
        observer.close()
        m.close()


def test_second_console_is_an_observer(sim):
    second = make_model(sim, master_id="second")
    intruder = RawPeer(sim, "intruder")  # a master that ignores what its console would allow
    first = ready_model(sim, master_id="first")  # last: nothing else keeps it from polling once enabled
    try:
        both = (first, second)
        wait_for(both, lambda: second.connected and second.status is not None, 5)
        assert second.holder == "first" and not second.has_control
        perm = second.permission("jog")
        assert not perm and perm.reason == "observer: control is held by first"
        second.submit(c.JogPress("axial", 1))
        assert second.held() == set(), "the observer's model sends no jog"
        intruder.announce()
        for _ in range(10):
            intruder.jog(axial=10.0)
            run_for(both, 0.02)
        wait_for(both, lambda: second.status.last_refusal is not None
                 and second.status.last_refusal.master == "intruder", 2, "refusal published")
        assert second.status.last_refusal.reason == "control is held by first"
        assert second.axes["axial"].measured == 0.0, "nothing moved"
        first.submit(c.RequestAction(p.ActionName.RELEASE_CONTROL))
        wait_for(both, lambda: second.holder == "", 2)
        second.submit(c.RequestAction(p.ActionName.TAKE_CONTROL))
        wait_for(both, lambda: second.has_control, 2, "second takes control")
        first.submit(c.RequestAction(p.ActionName.ESTOP))  # now an observer: its e-stop still stops the robot
        wait_for(both, lambda: second.state == "ESTOP", 2, "ESTOP from the observer")
        assert second.status.reason == "e-stop by first"
    finally:
        intruder.close()
        second.close()
        first.close()


def test_demo_child_simulator_dies_with_its_parent(tmp_path):
    script = (
        "import time\n"
        "from console.simproc import start_simulator, free_port\n"
        f"p = start_simulator('tcp/127.0.0.1:' + str(free_port()), 'orphan', log_level='WARNING')\n"
        "print(p.pid, flush=True)\n"
        "time.sleep(60)\n"
    )
    parent = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    child_pid = int(parent.stdout.readline())
    child = psutil.Process(child_pid)
    time.sleep(1.0)
    assert child.is_running()
    os.kill(parent.pid, signal.SIGKILL)
    parent.wait()
    child.wait(timeout=20)  # raises if the child outlives its parent (generous: a busy machine)
    assert not psutil.pid_exists(child_pid) or child.status() == psutil.STATUS_ZOMBIE


def test_telemetry_keeps_its_rate_after_a_burst_of_commands(sim):
    peer = RawPeer(sim, "burst")
    try:
        peer.wait(lambda: peer.latest_status() is not None, 10, "status")
        for _ in range(1000):  # each command triggers an extra sample; none may shift the fixed rate
            peer.jog()
            time.sleep(0.001)
        time.sleep(0.2)
        n_joints, n_status = len(peer.joints), len(peer.status)
        time.sleep(2.0)
        joints_hz = (len(peer.joints) - n_joints) / 2.0
        status_hz = (len(peer.status) - n_status) / 2.0
        assert joints_hz >= 150, f"joint state at {joints_hz} Hz (configured 200)"
        assert status_hz >= 8, f"status at {status_hz} Hz (configured 10)"
    finally:
        peer.close()


def test_the_simulators_models_run_below_its_loop_once_started(sim):
    # They start at the loop's priority (at nice 10 beside a busy machine's processes the start took
    # 10 s instead of 1.5 s), then drop below it: on Linux every thread of theirs 10 nice values below
    # the loop's; on Windows they keep the normal class under the loop's above-normal one.
    peer = RawPeer(sim, "nice")
    try:
        peer.wait(lambda: peer.latest_status() is not None, 30, "status")  # the models are ready
        loop = psutil.Process(sim.proc.pid)
        workers = [w for w in loop.children() if "spawn_main" in " ".join(w.cmdline())]
        assert len(workers) == 2, "the tip model and the camera renderer"
        if sys.platform == "win32":
            assert loop.nice() == psutil.ABOVE_NORMAL_PRIORITY_CLASS
            assert all(w.nice() == psutil.NORMAL_PRIORITY_CLASS for w in workers)
            return

        def nice_of_threads(proc: psutil.Process) -> set[int]:
            return {psutil.Process(t.id).nice() for t in proc.threads()}

        loop_nice = nice_of_threads(loop)
        assert len(loop_nice) == 1, loop_nice
        (expected,) = {min(19, n + 10) for n in loop_nice}
        for w in workers:
            assert nice_of_threads(w) == {expected}, w.cmdline()
    finally:
        peer.close()
