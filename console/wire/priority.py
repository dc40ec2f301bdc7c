"""Raising a process above normal priority, for the processes that keep time for the robot's safety:
the console (its GUI thread's polls keep the heartbeat going), its heartbeat keeper, and the simulated
slave (which stands in for an embedded controller). Where the OS refuses, they run at normal priority.
And holding the simulated slave's threads to one CPU."""

from __future__ import annotations

import os
import sys


def raise_priority(nice: int = -10, realtime: bool = False) -> tuple[bool, str]:
    """Raise this process above normal priority where the OS lets us: (raised, what was done). On
    Linux a nice value belongs to each thread: every thread that exists now is raised, and threads
    started afterwards inherit it; `realtime` asks for round-robin real-time scheduling first (for a
    process that sleeps nearly all the time: the heartbeat keeper), which other processes at raised
    nice values cannot delay. Windows has one class for the process: above normal."""
    if sys.platform == "win32":
        import ctypes

        ABOVE_NORMAL_PRIORITY_CLASS = 0x8000  # allowed to any user
        kernel32 = ctypes.windll.kernel32
        ctypes.windll.winmm.timeBeginPeriod(1)  # 1 ms timer resolution, or a 20 ms period jitters by 15 ms
        if kernel32.SetPriorityClass(kernel32.GetCurrentProcess(), ABOVE_NORMAL_PRIORITY_CLASS):
            return True, "above normal"
        return False, "normal (SetPriorityClass failed)"
    threads = _threads()
    if realtime and hasattr(os, "sched_setscheduler"):
        try:
            for tid in threads:
                os.sched_setscheduler(tid, os.SCHED_RR, os.sched_param(10))
            return True, "real-time (SCHED_RR 10)"
        except OSError:  # needs CAP_SYS_NICE or an RLIMIT_RTPRIO: a raised nice value instead
            pass
    try:
        _set_nice(threads, nice)
        return True, f"nice {nice}"
    except OSError:  # an unprivileged user (or a thread that just ended): at normal priority
        return False, f"nice {os.getpriority(os.PRIO_PROCESS, 0)} (raising it needs CAP_SYS_NICE)"


def hold_to_one_cpu() -> int | None:
    """Hold every thread of this process to one CPU, the last it may use (Linux; threads started
    afterwards inherit it): the simulated slave's loop and zenoh's receiving threads then stop and
    resume together when a hypervisor takes that CPU away, and the loop, seeing it was held up, knows
    it could not listen (docs/protocol.md). Returns the CPU, or None where the OS has no affinity."""
    if not hasattr(os, "sched_setaffinity"):
        return None
    cpu = max(os.sched_getaffinity(0))
    for tid in _threads():
        try:
            os.sched_setaffinity(tid, {cpu})
        except OSError:  # a thread that just ended
            pass
    return cpu


def lower_priority(steps: int) -> None:
    """Lower every thread of this process `steps` nice values below the calling thread (POSIX; anyone
    may). On Windows a child process keeps the normal class, already below its above-normal parent."""
    if hasattr(os, "setpriority"):
        _set_nice(_threads(), min(19, os.getpriority(os.PRIO_PROCESS, 0) + steps))


def _threads() -> list[int]:
    """This process's threads on Linux (a nice value is each thread's own); elsewhere the caller."""
    return [int(t) for t in os.listdir("/proc/self/task")] if os.path.isdir("/proc/self/task") else [0]


def _set_nice(threads: list[int], nice: int) -> None:
    for tid in threads:
        os.setpriority(os.PRIO_PROCESS, tid, nice)
