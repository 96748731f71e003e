"""Ctrl-C and SIGTERM while the drone lands never cut the motors (issue 14, item 1).

The signals are real (`os.kill` of this process, delivered to the main thread, where `collect` installs
`collector.interrupts.SignalGuard`) and sent at seeded random moments: the first in flight or during the
final landing, the later ones at a random poll of the simulated drone's blocking `land()`. Only a landing
that fails by itself, or the deliberate emergency key (Ctrl-\\ = SIGQUIT), may call `emergency()`."""

import json
import os
import random
import signal
import threading
from pathlib import Path

import pytest
import yaml
from _missions import check_run

from collector import cli
from collector.collect import CollectInterrupted, CollectOptions, collect
from collector.drone.base import DroneError
from collector.grid_file import load_grid
from collector.mission.machine import Mission
from collector.sim.drone import SimTello

ROOT = Path(__file__).resolve().parents[1]
LANDING_POLLS = 40  # a landing from 1.2 m takes ~50 polls of 0.05 s: the signals fall inside it


@pytest.fixture
def small_grid(tmp_path) -> Path:
    d = load_grid(ROOT / "grids" / "quick.yaml").to_dict()
    d["name"], d["area"]["points"], d["area"]["size"], d["heights"] = "land", [2, 1], [0.5, 0.0], [1.2]
    d["capture"]["frames"] = 50
    path = tmp_path / "land.yaml"
    path.write_text(yaml.safe_dump(d))
    return path


class Signals:
    """Sends signals: one at simulated time `flight_t` (from an rc command), the rest at landing polls."""

    def __init__(self, monkeypatch, flight: tuple[float, int] | None, landing: list[tuple[int, int]]):
        self.flight, self.landing = flight, dict(landing)
        self.sent, self.emergencies, self.polls, self.landed_mode = [], [], 0, None
        real_rc, real_wait, real_emergency = SimTello.send_rc, SimTello._wait_for, SimTello.emergency
        me = self

        def send_rc(drone, *rc):
            if me.flight is not None and drone.clock.now() >= me.flight[0]:
                signum, me.flight = me.flight[1], None  # (the first signal raises out of here)
                me._send(signum, f"flight t={drone.clock.now():.1f}")
            return real_rc(drone, *rc)

        def wait_for(drone, done, failed, timeout_s, what):
            if what != "land":
                return real_wait(drone, done, failed, timeout_s, what)

            def polled():
                me.polls += 1
                if me.polls in me.landing:
                    me._send(me.landing.pop(me.polls), f"landing poll {me.polls}")
                return done()

            real_wait(drone, polled, failed, timeout_s, what)
            me.landed_mode = drone.mode

        def emergency(drone):
            me.emergencies.append(drone.clock.now())
            return real_emergency(drone)

        monkeypatch.setattr(SimTello, "send_rc", send_rc)
        monkeypatch.setattr(SimTello, "_wait_for", wait_for)
        monkeypatch.setattr(SimTello, "emergency", emergency)

    def _send(self, signum: int, when: str) -> None:
        self.sent.append((signal.Signals(signum).name, when))
        os.kill(os.getpid(), signum)


def _draw(seed: int, n_landing: int, first_in_flight: bool) -> tuple[tuple[float, int] | None, list]:
    rng = random.Random(seed)
    sig = lambda: rng.choice([signal.SIGINT, signal.SIGTERM])  # noqa: E731
    polls = sorted(rng.sample(range(1, LANDING_POLLS), n_landing))
    return ((rng.uniform(5.0, 11.0), sig()) if first_in_flight else None), [(k, sig()) for k in polls]


CASES = [(seed, n, first) for seed in (1, 2) for n, first in ((1, True), (2, True), (2, False), (3, False))]


@pytest.mark.parametrize("seed, n_landing, first_in_flight", CASES,
                         ids=[f"seed{s}-{'flight+' if f else ''}{n}-in-landing" for s, n, f in CASES])
def test_more_signals_while_landing_never_cut_the_motors(tmp_path, small_grid, monkeypatch, capsys, seed,
                                                         n_landing, first_in_flight):
    flight, landing = _draw(seed, n_landing, first_in_flight)
    sig = Signals(monkeypatch, flight, landing)
    with pytest.raises(CollectInterrupted) as e:
        collect(CollectOptions(grid=small_grid, out=tmp_path / "runs", progress=False, rerun=False, seed=seed))
        if first_in_flight:
            pytest.fail("the mission ended before the first signal")
    total = len(sig.sent)
    assert total == n_landing + first_in_flight and not sig.landing, sig.sent  # every signal went out
    assert sig.emergencies == [], f"emergency() after {sig.sent}"
    assert sig.landed_mode == "landed" and e.value.landing == "landed" and not e.value.emergency
    err = capsys.readouterr().err
    assert err.count("landing continues") == total - 1 and "Ctrl-\\" in err  # each later signal: the warning
    meta = json.loads((e.value.run_dir / "meta.json").read_text())
    assert meta["status"] == "interrupted" and meta["status_info"]["stats"]["landing"] == "landed"
    assert meta["status_info"]["stats"]["emergency_stops"] == []
    if seed == 1 and n_landing == 2 and first_in_flight:  # and the run carries on
        monkeypatch.undo()
        collect(CollectOptions(resume=e.value.run_dir, progress=False, rerun=False))
        check_run(e.value.run_dir, frames_per_sensor=50)


def test_emergency_key_cuts_the_motors_and_the_cli_says_so(tmp_path, small_grid, monkeypatch, capsys):
    sig = Signals(monkeypatch, (6.0, signal.SIGINT), [(5, signal.SIGINT), (12, signal.SIGQUIT)])
    assert cli.main(["--grid", str(small_grid), "--out", str(tmp_path / "runs"), "--quiet", "--no-rerun"]) == 130
    assert len(sig.emergencies) == 1 and [s for s, _ in sig.sent] == ["SIGINT", "SIGINT", "SIGQUIT"]
    err = capsys.readouterr().err
    assert "EMERGENCY STOP" in err and "requested by the user" in err and "the drone landed" not in err
    meta = json.loads((next((tmp_path / "runs").iterdir()) / "meta.json").read_text())
    assert meta["status_info"]["stats"]["emergency_stops"] == ["requested by the user (Ctrl-\\)"]


def test_a_landing_that_fails_by_itself_is_an_emergency_stop_and_says_so(tmp_path, small_grid, monkeypatch,
                                                                         capsys):
    Signals(monkeypatch, (6.0, signal.SIGINT), [])
    emergencies = []
    monkeypatch.setattr(SimTello, "land", lambda self: (_ for _ in ()).throw(DroneError("land: no reply")))
    real = SimTello.emergency
    monkeypatch.setattr(SimTello, "emergency", lambda self: (emergencies.append(1), real(self)))
    assert cli.main(["--grid", str(small_grid), "--out", str(tmp_path / "runs"), "--quiet", "--no-rerun"]) == 130
    err = capsys.readouterr().err
    assert emergencies == [1] and "EMERGENCY STOP" in err and "landing failed" in err and "no reply" in err


def test_keyboard_interrupts_inside_land_without_the_guard_keep_landing(tmp_path, small_grid, monkeypatch):
    """Off the main thread no handler can be installed: Python's own KeyboardInterrupt reaches `land()`
    (twice here). The mission re-issues the landing; it used to take that for a landing failure."""
    raised, emergencies = [0], []
    real_land, real_emergency = SimTello.land, SimTello.emergency

    def land(self):
        if raised[0] < 2:
            raised[0] += 1
            raise KeyboardInterrupt
        return real_land(self)

    monkeypatch.setattr(SimTello, "land", land)
    monkeypatch.setattr(SimTello, "emergency", lambda self: (emergencies.append(1), real_emergency(self)))
    mission_box, errors = {}, []
    real_run = Mission.run

    def run(self):
        mission_box["m"] = self
        return real_run(self)

    monkeypatch.setattr(Mission, "run", run)

    def target():
        try:
            collect(CollectOptions(grid=small_grid, out=tmp_path, progress=False, rerun=False))
        except BaseException as e:  # noqa: BLE001
            errors.append(e)

    th = threading.Thread(target=target)
    th.start()
    th.join(120)
    assert len(errors) == 1 and isinstance(errors[0], CollectInterrupted), errors  # the first: stop the mission
    m = mission_box["m"]
    assert raised[0] == 2 and emergencies == [] and m.stats.landing == "landed" and errors[0].landing == "landed"
    assert m.stats.interrupts_while_landing == 1 and m.drone.mode == "landed"  # the second: landing went on


@pytest.mark.parametrize("where", ["rig", "connect"])
def test_a_signal_during_start_up_is_a_clean_stop(tmp_path, small_grid, monkeypatch, capsys, where):
    """Ctrl-C while the rig is built or the drone connects: no traceback, the message says nothing flew."""
    import collector.collect as collect_module

    def interrupt(*_a, **_k):
        os.kill(os.getpid(), signal.SIGINT)

    if where == "rig":
        real = collect_module.Rig

        def rig(*a, **k):
            interrupt()
            return real(*a, **k)

        monkeypatch.setattr(collect_module, "Rig", rig)
    else:
        monkeypatch.setattr(SimTello, "connect", interrupt)
    takeoffs = []
    monkeypatch.setattr(SimTello, "takeoff", lambda self: takeoffs.append(1))
    assert cli.main(["--grid", str(small_grid), "--out", str(tmp_path / "runs"), "--quiet", "--no-rerun"]) == 130
    err = capsys.readouterr().err
    assert "before take-off: nothing flew" in err and "Traceback" not in err and takeoffs == []
    runs = list((tmp_path / "runs").iterdir()) if (tmp_path / "runs").exists() else []
    for run_dir in runs:  # a run folder started before the signal says what happened
        assert json.loads((run_dir / "meta.json").read_text())["status"] == "interrupted"


def test_a_second_signal_while_a_real_tello_adapter_lands(tmp_path, small_grid, monkeypatch, capsys):
    """The real-code path: `TelloDrone` (stock djitellopy) against the Tello emulator. The first SIGINT in
    flight, the second from another thread while djitellopy waits for the reply to `land`: the landing is
    not broken off and the emulated drone never receives `emergency`."""
    dt = pytest.importorskip("djitellopy.tello")
    import gc
    import logging
    import time

    from _tello import tello_ports

    from collector.drone.tello import TelloDrone
    from collector.sim.tello_emulator import h264_available

    if not h264_available():
        pytest.skip("this PyAV build has no H.264 encoder")
    emergencies, lands = [], []
    real_emergency, real_land, real_rc = SimTello.emergency, TelloDrone.land, TelloDrone.send_rc
    monkeypatch.setattr(SimTello, "emergency", lambda self: (emergencies.append(1), real_emergency(self)))
    t_first = [None]

    def send_rc(self, *rc):
        if t_first[0] is None and self.clock.now() > 8.0:
            t_first[0] = self.clock.now()
            os.kill(os.getpid(), signal.SIGINT)
        return real_rc(self, *rc)

    def land(self):
        lands.append(1)
        threading.Timer(0.3, os.kill, (os.getpid(), signal.SIGINT)).start()
        return real_land(self)

    monkeypatch.setattr(TelloDrone, "send_rc", send_rc)
    monkeypatch.setattr(TelloDrone, "land", land)
    with tello_ports(wait_s=30.0):
        dt.Tello.LOGGER.setLevel(logging.WARNING)
        dt.drones.pop("127.0.0.1", None)
        with pytest.raises(CollectInterrupted) as e:
            collect(CollectOptions(grid=small_grid, drone="tello", tello_host="127.0.0.1", emulator_speed=3.0,
                                   out=tmp_path, progress=False, rerun=False))
        time.sleep(0.5)  # the timer's signal has gone out
        gc.collect()
        dt.drones.pop("127.0.0.1", None)
    assert t_first[0] is not None and lands == [1] and emergencies == []
    assert e.value.landing == "landed" and "landing continues" in capsys.readouterr().err
