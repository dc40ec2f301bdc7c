"""Application start-up for `demo` and `connect`: Qt, the model, the window, the child simulator."""

from __future__ import annotations

import argparse
import logging
import os
import sys

from console.config import ConsoleConfig
from console.link import ZenohLink
from console.model import ConsoleModel
from console.simproc import free_port, start_simulator, stop_simulator

log = logging.getLogger(__name__)

POLL_HZ = 60  # draining the link: input and safety state reach the model within ~16 ms
VIEW_HZ = 30  # repainting: the window redraws at most this often, whatever the telemetry rate


def make_app(headless: bool):
    """The QApplication, themed. Headless means offscreen, which must be chosen before it exists."""
    if headless:
        os.environ["QT_QPA_PLATFORM"] = "offscreen"
    from PySide6 import QtCore, QtGui, QtWidgets

    import resources

    app = QtWidgets.QApplication.instance()
    if app is None:
        QtGui.QGuiApplication.setHighDpiScaleFactorRoundingPolicy(
            QtCore.Qt.HighDpiScaleFactorRoundingPolicy.PassThrough)  # crisp at 200 % (2880x1920)
        app = QtWidgets.QApplication(sys.argv[:1])
    app.setApplicationName("BronchoConsole")
    app.setOrganizationName("BronchoConsole")
    app.setStyle("Fusion")
    app.setStyleSheet(resources.path("dark.qss").read_text(encoding="utf-8"))
    return app


def build_window(model: ConsoleModel):
    """The main window wired to `model`, with the poll timer that drives it."""
    from PySide6 import QtCore

    from ui.main_window import MainWindow

    window = MainWindow(model, view_hz=VIEW_HZ)
    timer = QtCore.QTimer(window)
    timer.setTimerType(QtCore.Qt.PreciseTimer)
    timer.timeout.connect(model.poll)
    timer.start(int(1000 / POLL_HZ))
    window.poll_timer = timer
    return window


def run(args: argparse.Namespace) -> int:
    sim = model = None
    if args.command == "demo":
        endpoint = f"tcp/127.0.0.1:{free_port()}"
        cfg = ConsoleConfig.load(args.config, robot_id=args.robot_id or "demo", connect=endpoint)
        sim = start_simulator(endpoint, cfg.robot_id, args.sim_config, args.log_level)
    else:
        cfg = ConsoleConfig.load(args.config, robot_id=args.robot_id, connect=args.endpoint)
    try:
        app = make_app(args.headless)
        model = ConsoleModel(cfg, ZenohLink(cfg.connect))
        app.aboutToQuit.connect(model.close)  # zenoh threads are non-daemon: always close
        model.start()
        window = build_window(model)
        w = cfg.window
        window.resize(w["width"], w["height"])
        if args.fullscreen or w["fullscreen"]:
            window.showFullScreen()
        else:
            window.show()
        if args.headless:
            from ui.tour import run_scenario

            return run_scenario(args.scenario, window, model, args.out)
        return app.exec()
    finally:
        if model is not None:
            model.close()
        if sim is not None:
            stop_simulator(sim)
