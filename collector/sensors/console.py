"""Serial sensors: ESP32-S3 boards on Espressif's stock esp-radar `console_test` firmware, driven over USB.

One worker thread per port owns it (pyserial): it restarts the board (as Espressif's desktop tool does),
waits through the boot log for the `csi> ` prompt, sets the CSI output (LLTF, decimal), sets the rate of
the firmware's own pings to its gateway (`radar --send_data_interval`; builds without it get `ping -i`),
joins the network of the hardware file and waits for CSI lines from the drone's MAC. Then it reads lines,
stamps each CSI line with the host clock and keeps the drone's frames of the capture in progress. A boot
log in the stream means the board reset: it is configured again, and the capture goes on without it until
it streams again. `ConsoleSensors` implements the sensor port (PORTS: ids, describe, check, start_capture,
poll, stop_capture, close); `poll` never blocks. Captures are cut by host receive time, since the firmware
does not stop after N frames: a sensor is done with N frames from the drone, or when the capture's window
(N / rate plus slack) is over. Lost = gaps in the chip's line counter (lines the host never got). Every
preflight problem reads `sensor ID (PORT): what was seen; what to check` (docs/hardware.md lists them).
"""

from __future__ import annotations

import logging
import re
import threading
import time
from collections import deque
from collections.abc import Callable

import serial

from collector.clock import Clock
from collector.csi.frame import CsiFrame
from collector.csi.parse import MAX_LINE_CHARS, try_parse_line
from collector.hardware import ConsoleSettings, Network, SensorLink
from collector.ports import SensorStats

log = logging.getLogger("ciuav.console")
PROMPT = b"csi> "
_BOOT = (b"ESP-ROM:", b"rst:0x", b"ets ")  # first lines of an ESP32-S3 (or ESP32) boot
_ANSI = re.compile(rb"\x1b\[[0-9;]*[A-Za-z]")  # ESP-IDF colours its log lines
_ERRORS = ("Unrecognized command", "non-zero error code", "invalid option", "missing option", "requires an argument")
_IP = re.compile(r"sta ip: ([\d.]+)")
_BSSID = re.compile(r"bssid(?: =|:) ([0-9a-fA-F:]{17})")
_TAG_CHARS = re.compile(r"[^A-Za-z0-9_-]")
Opener = Callable[[str, int], serial.SerialBase]


def _open(port: str, baud: int) -> serial.SerialBase:
    return serial.serial_for_url(port, baudrate=baud, timeout=0.05)


class _Capture:
    def __init__(self, capture_id: str, n: int, rate_hz: float, t0: float, window_s: float):
        self.capture_id, self.n, self.rate_hz, self.t0, self.t_end = capture_id, n, rate_hz, t0, t0 + window_s
        self.frames: list[CsiFrame] = []
        self.seqs: list[int] = []  # the chip's line counter of every CSI line in the window (any MAC)
        self.bad = 0


class ConsoleSensor:
    """One board: its port, and the worker thread that configures it and reads it."""

    def __init__(self, link: SensorLink, network: Network, settings: ConsoleSettings, rate_hz: float, clock: Clock,
                 opener: Opener = _open, on_frame: Callable[[CsiFrame], None] | None = None):
        self.id, self.port, self.baud = link.id, link.serial, link.baud
        self.on_frame = on_frame  # streaming (live): every frame from the drone goes here, none into captures
        self.network, self.settings, self.rate_hz, self.clock = network, settings, rate_hz, clock
        self.name = f"sensor {self.id} ({self.port})"
        self.drone_mac = network.drone_mac
        self.state = "opening"  # opening, booting, configuring, joining, starting, streaming, failed
        self.problem: str | None = None
        self.ip: str | None = None  # from the console's `sta ip:` line once joined
        self.bssid: str | None = None  # the access point's MAC, from the join log
        self._answer: list[str] | None = None  # console lines since the last command was sent
        self.reboots = 0
        self.drone_frames = 0  # CSI lines from the drone since the port opened
        self.macs: dict[str, int] = {}  # CSI lines per transmitter, for the "not from the drone" message
        self.skipped = {"not_csi": 0, "glued": 0, "bad": 0, "oversized": 0}
        self.recent: deque[str] = deque(maxlen=8)  # last non-CSI lines, for error messages
        self.bytes_seen = 0
        self._opener = opener
        self._serial: serial.SerialBase | None = None
        self._pending = b""
        self._prompt = False
        self._echo: str | None = None  # the command whose echo is awaited
        self._boot_seen = False
        self._lock = threading.Lock()
        self._capture: _Capture | None = None
        self._commands: deque[str] = deque()
        self._changed = threading.Condition(self._lock)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True, name=f"console-{self.id}")
        self._thread.start()

    # -- reading ---------------------------------------------------------------------------------------

    def _read(self) -> None:
        """Take in what arrived (at most one read timeout of waiting) and handle every complete line."""
        ser = self._serial
        try:
            chunk = ser.read(max(1, ser.in_waiting))
        except (serial.SerialException, OSError, TypeError) as exc:
            raise _Unplugged(str(exc)) from None
        if not chunk:
            return
        self.bytes_seen += len(chunk)
        self._pending += chunk
        *lines, self._pending = self._pending.split(b"\n")
        if b"\x1b" in self._pending:
            self._pending = _ANSI.sub(b"", self._pending)
        for line in lines:
            if b"\x1b" in line:
                line = _ANSI.sub(b"", line)
            self._on_line(self._prompts(line.rstrip(b"\r")))
        if self._pending.endswith(PROMPT):
            self._prompts(self._pending)
            self._pending = b""
        elif len(self._pending) > MAX_LINE_CHARS:  # no newline in sight: garbage on the wire
            self.skipped["oversized"] += 1
            self._pending = b""

    def _prompts(self, line: bytes) -> bytes:
        """Note the prompts in a line (a prompt counts once the echo of the command sent has come back:
        one before it is the previous command's) and return the line without them."""
        if PROMPT not in line and self._echo is None:
            return line
        parts = line.split(PROMPT)
        for i, part in enumerate(parts):
            if i and self._echo is None:
                self._prompt = True
            if self._echo is not None and self._echo.encode() in part:
                self._echo = None
        return b"".join(parts)

    def _on_line(self, line: bytes) -> None:
        if line.startswith(_BOOT) or b"ESP-ROM:" in line:
            self._boot_seen = True
            if self.state == "streaming":
                raise _Rebooted()
        at = line.find(b"CSI_DATA")
        if at < 0:
            text = line.decode("utf-8", "replace").strip()
            if text:
                self.recent.append(text[:160])
                if self._answer is not None:
                    self._answer.append(text)
                if m := _BSSID.search(text):
                    self.bssid = m.group(1).lower()
                if m := _IP.search(text):
                    self.ip = m.group(1)
            self.skipped["not_csi"] += 1
            return
        if at > 0:  # log text glued before the line (two tasks printing at once): keep what follows
            self.skipped["glued"] += 1
            line = line[at:]
        result = try_parse_line(line, None, self.id, self.clock.now())
        with self._lock:
            cap = self._capture
            if isinstance(result, str):
                self.skipped["bad" if result != "oversized" else "oversized"] += 1
                if cap is not None and result != "not_csi":
                    cap.bad += 1
                return
            self.macs[result.mac] = self.macs.get(result.mac, 0) + 1
            if self.drone_mac is None and self.network.topology == "direct" and self.state == "starting":
                self.drone_mac = result.mac  # direct, joined, no bssid in the log: the AP answering is the drone
            in_window = cap is not None and cap.t0 <= result.host_time <= cap.t_end
            if in_window:
                cap.seqs.append(result.seq)
            if result.mac != self.drone_mac:
                return
            self.drone_frames += 1
            if in_window and len(cap.frames) < cap.n and self.on_frame is None:
                cap.frames.append(result)
            self._changed.notify_all()
        if self.on_frame is not None:
            self.on_frame(result)

    # -- commands --------------------------------------------------------------------------------------

    def _write(self, command: str) -> None:
        try:
            self._serial.write(command.encode("utf-8") + b"\r\n")
        except (serial.SerialException, OSError) as exc:
            raise _Unplugged(str(exc)) from None

    def _wait(self, until: Callable[[], bool], timeout_s: float, poke_s: float | None = None) -> bool:
        deadline = time.monotonic() + timeout_s
        poke = time.monotonic() + (poke_s or timeout_s)
        while not until():
            if self._stop.is_set() or time.monotonic() >= deadline:
                return False
            if poke_s and time.monotonic() >= poke:
                self._write("")  # an empty line: the console answers with a fresh prompt
                poke = time.monotonic() + poke_s
            self._read()
        return True

    def _command(self, command: str, timeout_s: float = 2.0) -> str | None:
        """Run one console command; None when it was accepted, else the console's complaint."""
        self._prompt, self._answer, self._echo = False, [], command
        self.recent.append(f"> {command}")
        self._write(command)
        try:
            if not self._wait(lambda: self._prompt, timeout_s):
                return f"no prompt after `{command}` within {timeout_s:.0f} s"
            return next((text for text in self._answer if any(e in text for e in _ERRORS)), None)
        finally:
            self._answer = self._echo = None

    def _last(self) -> str:
        lines = [t for t in self.recent if not t.startswith("> ")][-3:]
        return " | ".join(lines) if lines else "nothing"

    # -- configuration -----------------------------------------------------------------------------------

    def _configure(self, restart: bool) -> str | None:
        s, net = self.settings, self.network
        self.state, self._prompt = "booting", False
        if restart:
            self._boot_seen = False
            self._write("")
            self._write("restart")
            self._wait(lambda: self._boot_seen, min(1.0, s.boot_timeout_s))
            self._prompt = False
        if not self._wait(lambda: self._prompt, s.boot_timeout_s, poke_s=0.5):
            if not self.bytes_seen:
                return (f"{self.name}: nothing received in {s.boot_timeout_s:.0f} s; check that the board is "
                        "powered and on this port, and that no other program (idf.py monitor, esp_csi_tool.py) "
                        "holds the port")
            return (f"{self.name}: no `csi> ` prompt within {s.boot_timeout_s:.0f} s ({self.bytes_seen} bytes seen, "
                    f"last: {self._last()!r}); check that it runs esp-radar console_test and the baud rate "
                    f"({self.baud}; console_test's console runs at 2000000)")
        self.state = "configuring"
        interval_ms = max(1, round(1000.0 / self.rate_hz))
        for cmd in (f"radar --csi_output_type {s.output_type} --csi_output_format decimal", "radar --csi_start"):
            problem = self._command(cmd)
            if problem:
                return f"{self.name}: the console refused `{cmd}`: {problem!r}; is this esp-radar console_test?"
        auto_ping = self._command(f"radar --send_data_interval {interval_ms}") is None
        self.state, self.ip, self.bssid = "joining", None, None
        if s.join == "sta":
            cmd = f"sta {net.ssid}" + (f" {net.password}" if net.password else "")
        else:
            cmd = f'wifi_config --ssid "{net.ssid}"' + (f" --password {net.password}" if net.password else "")
        problem = self._command(cmd, timeout_s=s.join_timeout_s)
        if problem and "no prompt" not in problem:
            return f"{self.name}: the console refused `{cmd.split()[0]}`: {problem!r}; set console.join in the file"
        if not self._wait(lambda: self.ip is not None, s.join_timeout_s):
            return (f"{self.name}: did not join {net.ssid!r} within {s.join_timeout_s:.0f} s (last: {self._last()!r}); "
                    "check network.ssid and network.password, that the drone (or router) is on and near, and that "
                    "its access point takes one more station (the Tello's AP may refuse the laptop plus three "
                    "sensors: see docs/hardware.md)")
        if self.drone_mac is None and net.topology == "direct" and self.bssid:
            self.drone_mac = self.bssid
        self.state = "starting"
        if net.topology == "direct" and not auto_ping:
            problem = self._command(f"ping -i {interval_ms}")
            if problem:
                return f"{self.name}: the console refused `ping -i {interval_ms}`: {problem!r}"
        start = self.drone_frames
        if not self._wait(lambda: self.drone_frames > start, s.csi_timeout_s):
            others = {m: k for m, k in self.macs.items() if m != self.drone_mac}
            if others:
                return (f"{self.name}: prints CSI only from {sorted(others)}, none from the drone "
                        f"({self.drone_mac}); check network.drone_mac (in the router topology stock console_test "
                        "keeps only its access point's frames: see docs/hardware.md)")
            return (f"{self.name}: joined {net.ssid!r} (ip {self.ip}) but printed no CSI in {s.csi_timeout_s:.0f} s "
                    f"(last: {self._last()!r}); check that the drone answers pings and the firmware's CSI output "
                    "(radar --csi_start)")
        return None

    def _run(self) -> None:
        """Open, configure, stream; configure again after a reboot, reopen after the port went away."""
        while not self._stop.is_set():
            try:
                self._serial = self._opener(self.port, self.baud)
            except (serial.SerialException, OSError, ValueError) as exc:
                self._fail(f"{self.name}: cannot open the serial port: {exc}; check the USB cable, the port name "
                           "(ls /dev/serial/by-id/) and that you may use it (the dialout group)")
                self._stop.wait(1.0)
                continue
            try:
                self._session()
            except _Unplugged as exc:
                self._fail(f"{self.name}: the serial port failed: {exc}; check the USB cable")
                self._serial.close()
                self._stop.wait(1.0)

    def _session(self) -> None:
        restart = True
        while not self._stop.is_set():
            try:
                problem = self._configure(restart)
                restart = False
                if problem:
                    self._fail(problem)
                    self._boot_seen = False
                    self._wait(lambda: self._boot_seen, self.settings.boot_timeout_s)  # then try again
                    continue
                with self._lock:
                    self.state, self.problem = "streaming", None
                    self._changed.notify_all()
                self._stream()
            except _Rebooted:
                self.reboots += 1
                log.warning("%s rebooted (boot log in its stream); configuring it again", self.name)

    def _stream(self) -> None:
        while not self._stop.is_set():
            while self._commands:
                self._write(self._commands.popleft())
            self._read()

    def _fail(self, problem: str) -> None:
        with self._lock:
            repeated = problem == self.problem
            self.state, self.problem = "failed", problem
            self._changed.notify_all()
        if not repeated:
            log.warning("%s", problem)

    # -- for ConsoleSensors --------------------------------------------------------------------------------

    def wait_ready(self, timeout_s: float) -> str | None:
        """Block until it streams from the drone (None) or failed (its problem), at most timeout_s."""
        deadline = time.monotonic() + timeout_s
        with self._lock:
            while self.state not in ("streaming", "failed") and time.monotonic() < deadline:
                self._changed.wait(min(0.1, max(0.0, deadline - time.monotonic())))
            if self.state == "streaming":
                return None
            return self.problem or f"{self.name}: still {self.state} after {timeout_s:.0f} s (last: {self._last()!r})"

    def begin(self, capture_id: str, n: int, rate_hz: float, window_s: float) -> bool:
        tag = _TAG_CHARS.sub("", capture_id)[-15:] or "ciuav"
        with self._lock:
            self._capture = _Capture(capture_id, n, rate_hz, self.clock.now(), window_s)
            streaming = self.state == "streaming"
        if streaming and self.on_frame is None:  # tag the lines of this capture (taget columns) for the record
            self._commands.append(f"radar --collect_number 1 --collect_tagets {tag} "
                                  f"--collect_duration {max(1, round(window_s * 1000))}")
        return streaming

    def finished(self, now: float) -> bool:
        with self._lock:
            cap = self._capture
            return cap is None or len(cap.frames) >= cap.n or now >= cap.t_end

    def end(self) -> tuple[list[CsiFrame], SensorStats]:
        with self._lock:
            cap, self._capture = self._capture, None
        if cap is None:
            return [], SensorStats()
        gaps = sum(b - a - 1 for a, b in zip(cap.seqs, cap.seqs[1:], strict=False) if b > a)  # a reset restarts
        return cap.frames, SensorStats(frames=len(cap.frames), lost=max(0, gaps - cap.bad), bad=cap.bad)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=3.0)
        if self._serial is not None:
            self._serial.close()


class _Rebooted(Exception):
    pass


class _Unplugged(Exception):
    pass
