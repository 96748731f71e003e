"""ESP32-S3 sensors on Espressif's stock esp-radar `console_test` firmware, on pseudo-terminals, for the tests.

Each `ConsoleEmulator` owns a pty (`os.openpty`); the host opens `emulator.port` with pyserial exactly as it
opens /dev/ttyUSB0. It prints an ESP-IDF boot log and the `csi> ` prompt (the console in dumb mode: it echoes
what it is sent), answers `help`, `restart`, `radar`, `wifi_config`, `sta`, `ping` and `query` with the
firmware's log lines, `Unrecognized command` for anything else and the argtable error plus `Command returned
non-zero error code: 0xffffffff (ESP_FAIL)` for a bad option. Once it has joined the access point (the
simulated drone's, in the direct topology) it prints one CSI line per ping reply, in the chip's own format
(`CSI_DATA,...,"[v,v,...]"`, header with the chip's column names first), the CSI computed by the simulated
world for the drone's true pose at that moment. Like the current firmware it pings its gateway by itself
once it has an address (`radar --send_data_interval MS`, default 10 ms); `auto_ping=False` models builds
that need an explicit `ping -i MS` (and have no `--send_data_interval`).

Serial is wall time: the clock must run in real time (`WallClock` or `SimClock(speed=...)`), as for the
Tello emulator. Faults (`ConsoleFaults`): a reboot at a given time (boot log again, every setting lost), lost
lines, log text glued into CSI lines, frames from another transmitter, a sensor that never shows the prompt
or cannot join. docs/hardware.md lists what the real firmware does and what the emulator leaves out.
"""

from __future__ import annotations

import errno
import os
import random
import shlex
import threading
import time
import tty
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from collector.clock import Clock
from collector.csi.frame import CsiFrame

FrameSource = Callable[[list[float]], list[CsiFrame | None]]  # times -> one frame per time (None: lost)
HEADER = ("type,sequence,timestamp,taget_seq,taget,mac,rssi,rate,sig_mode,mcs,bandwidth,smoothing,not_sounding,"
          "aggregation,stbc,fec_coding,sgi,noise_floor,ampdu_cnt,channel,secondary_channel,local_timestamp,ant,"
          "sig_len,rx_state,agc_gain,fft_gain,len,first_word,data")
PROMPT = b"csi> "
FAIL = "Command returned non-zero error code: 0xffffffff (ESP_FAIL)"
FOREIGN_MAC = "a4:c3:f0:11:22:33"  # another device on the channel (a phone)
_RADAR_INT = {"--collect_number", "--collect_duration", "--send_data_interval", "--channel_filter",
              "--scale_shift", "--predict_buff_size", "--predict_outliers_number"}
_RADAR_STR = {"--collect_tagets", "--csi_output_type", "--csi_output_format", "--predict_someone_threshold",
              "--predict_someone_sensitivity", "--predict_move_threshold", "--predict_move_sensitivity"}
_RADAR_FLAG = {"--csi_start", "--csi_stop", "--train_start", "--train_stop", "--train_add"}


@dataclass
class ConsoleFaults:
    reboot_at: tuple[float, ...] = ()  # clock times at which the chip resets (a brown-out, a loose cable)
    drop_rate: float = 0.0  # share of CSI lines lost on the way to the host
    glue_rate: float = 0.0  # share of CSI lines with a log line glued in front (half of them mid-line)
    foreign_rate: float = 0.0  # share of extra lines from another transmitter (FOREIGN_MAC)
    mute: bool = False  # prints nothing readable (wrong baud rate, other firmware): never a prompt
    join_fails: bool = False  # the access point never answers (full, out of range, wrong password)
    silent: bool = False  # joins but prints no CSI (e.g. its filter keeps only another transmitter's frames)
    injected: Counter = field(default_factory=Counter)  # what the emulator did (its `injected`), for the tests


class ConsoleEmulator:
    def __init__(self, sensor_id: int, source: FrameSource, clock: Clock, ssid: str, password: str | None,
                 ap_mac: str, faults: ConsoleFaults | None = None, seed: int = 0, auto_ping: bool = True,
                 sta_mac: str | None = None, channel: int = 6, boot_s: float = 0.2, join_s: float = 0.3):
        if getattr(clock, "realtime", True) is False:
            raise ValueError("the console emulator needs a real-time clock (serial is wall time): "
                             "WallClock or SimClock(speed=...)")
        self.sensor_id, self.source, self.clock = sensor_id, source, clock
        self.ssid, self.password, self.ap_mac, self.channel = ssid, password or None, ap_mac, channel
        self.faults = faults or ConsoleFaults()
        self.auto_ping, self.boot_s, self.join_s = auto_ping, boot_s, join_s
        self.sta_mac = sta_mac or f"7c:df:a1:00:00:{sensor_id:02x}"
        self._rng = random.Random(seed * 7919 + sensor_id)
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)
        os.set_blocking(self._master, False)
        self.port = os.ttyname(self._slave)
        self.injected = self.faults.injected  # shared with the faults, so a test that only holds those sees it
        for key in ("reboots", "dropped", "glued", "foreign", "lines", "overrun", "joins"):
            self.injected.setdefault(key, 0)
        self.commands: list[str] = []  # every command line received, for the tests
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self._reboots_done = 0
        self._boot()
        self._threads = [threading.Thread(target=self._read_commands, daemon=True, name=f"console-{sensor_id}-rx"),
                         threading.Thread(target=self._stream, daemon=True, name=f"console-{sensor_id}-csi")]
        for t in self._threads:
            t.start()

    # -- output ----------------------------------------------------------------------------------------

    def _write(self, data: bytes) -> None:
        """Like a UART: what the host does not take in time is lost (the pty buffer is the FIFO)."""
        while data and not self._stop.is_set():
            try:
                n = os.write(self._master, data)
            except BlockingIOError:
                self.injected["overrun"] += 1
                return
            except OSError as e:
                if e.errno in (errno.EIO, errno.EBADF):
                    return
                raise
            data = data[n:]

    def _ms(self) -> int:
        return int((time.monotonic() - self._boot_wall) * 1000)

    def _log(self, tag: str, text: str, level: str = "I") -> None:
        colour = {"I": "32", "W": "33", "E": "31"}[level]  # ESP-IDF's default CONFIG_LOG_COLORS
        self._write(f"\x1b[0;{colour}m{level} ({self._ms()}) {tag}: {text}\x1b[0m\r\n".encode())

    def _boot(self) -> None:
        """Power-on (or reset): every setting is back to the firmware's defaults."""
        with self._lock:
            self._boot_wall = time.monotonic()
            self.connected = False
            self.csi_on = True  # console_test starts the radar at boot
            self.interval_ms = 10
            self.pings: list[int] = []  # intervals of the running ping sessions (ms)
            self.count = 0
            self.collect_number, self.taget, self._collect_until = 0, "unknown", None
            self._next_t: float | None = None
            self._line = b""
            self._prompt_due = False
            self._ready_at = time.monotonic() + self.boot_s
        if self.faults.mute:
            self._write(bytes(self._rng.randrange(256) for _ in range(200)))
            return
        reset = "0x1 (POWERON)" if not self.injected["reboots"] else "0xc (RTC_SW_CPU_RST)"
        self._write((f"ESP-ROM:esp32s3-20210327\r\nBuild:Mar 27 2021\r\nrst:{reset},boot:0x8 (SPI_FAST_FLASH_BOOT)\r\n"
                     "SPIWP:0xee\r\nmode:DIO, clock div:1\r\nentry 0x403c98d4\r\n").encode())
        for tag, text in (("boot", "ESP-IDF v5.0.2 2nd stage bootloader"), ("cpu_start", "Starting scheduler."),
                          ("pp", "pp rom version: e7ae62f"), ("wifi", f"mode : sta ({self.sta_mac})"),
                          ("wifi", "enable tsf")):
            self._log(tag, text)
        self._write(b"\r\nType 'help' to get the list of commands.\r\nUse UP/DOWN arrows to navigate through command "
                    b"history.\r\nPress TAB when typing command name to auto-complete.\r\n"
                    b"\r\nYour terminal application does not support escape sequences.\n\n"
                    b"Line editing and history features are disabled.\n\nOn Windows, try using Putty instead.\r\n")
        self._prompt_due = True  # once booted (the command thread prints it)

    # -- input -----------------------------------------------------------------------------------------

    def _read_commands(self) -> None:
        while not self._stop.is_set():
            if self._prompt_due and time.monotonic() >= self._ready_at:
                self._prompt_due = False
                self._write(PROMPT)
            try:
                data = os.read(self._master, 4096)
            except BlockingIOError:
                time.sleep(0.005)
                continue
            except OSError:
                return
            if self.faults.mute:  # at the wrong baud rate every byte is noise, both ways
                self._write(bytes(self._rng.randrange(256) for _ in range(8 * len(data))))
                continue
            for byte in data:
                c = bytes([byte])
                if time.monotonic() < self._ready_at or self.faults.mute:
                    continue  # still booting: the UART FIFO is not read yet
                if c in (b"\r", b"\n"):
                    line, self._line = self._line, b""
                    self._write(b"\r\n")
                    self._run(line.decode("utf-8", "replace").strip())
                    if not self._prompt_due:  # `restart` reboots: the new prompt comes after the boot log
                        self._write(PROMPT)
                elif c in (b"\x08", b"\x7f"):
                    self._line = self._line[:-1]
                else:
                    self._line += c
                    self._write(c)  # linenoise in dumb mode echoes every character

    def _run(self, line: str) -> None:
        if not line:
            return
        self.commands.append(line)
        try:
            argv = shlex.split(line)
        except ValueError:
            argv = line.split()
        cmd, args = argv[0], argv[1:]
        handler = {"radar": self._radar, "wifi_config": self._wifi_config, "sta": self._sta, "ping": self._ping,
                   "query": self._query, "restart": self._restart, "help": self._help}.get(cmd)
        if handler is None:
            self._write(b"Unrecognized command\r\n")
            return
        problem = handler(args)
        if problem:
            self._write(f"{cmd}: {problem}\r\n{FAIL}\r\n".encode())

    def _help(self, args: list[str]) -> None:
        for name in ("help", "restart", "ping", "wifi_config", "sta", "ap", "query", "radar"):
            self._write(f"{name}  ...\r\n".encode())

    def _restart(self, args: list[str]) -> None:
        self._log("system_cmd", "Restarting")
        self._boot()

    def _radar(self, args: list[str]) -> str | None:
        opts: dict[str, object] = {}
        i = 0
        while i < len(args):
            a = args[i]
            if a in _RADAR_FLAG:
                opts[a] = True
            elif a in _RADAR_INT or a in _RADAR_STR:
                if i + 1 >= len(args):
                    return f'option "{a}" requires an argument'
                i += 1
                if a in _RADAR_INT:
                    try:
                        opts[a] = int(args[i])
                    except ValueError:
                        return f'invalid argument "{args[i]}" to option {a}'
                else:
                    opts[a] = args[i]
            else:
                return f'invalid option "{a}"'
            if a == "--send_data_interval" and not self.auto_ping:
                return f'invalid option "{a}"'  # builds without their own pings have no such option
            i += 1
        with self._lock:
            if all(k in opts for k in ("--collect_number", "--collect_tagets", "--collect_duration")):
                self.collect_number, self.taget = int(opts["--collect_number"]), str(opts["--collect_tagets"])[:15]
                self._collect_until = time.monotonic() + self.collect_number * int(opts["--collect_duration"]) / 1e3
            if "--send_data_interval" in opts:
                self.interval_ms = max(1, int(opts["--send_data_interval"]))
            if "--csi_start" in opts:
                self.csi_on = True
            if "--csi_stop" in opts:
                self.csi_on = False
        return None

    def _join(self, ssid: str, password: str | None) -> None:
        self._log("wifi_cmd", f"sta connecting to '{ssid}'")
        ok = ssid == self.ssid and (password or None) == self.password and not self.faults.join_fails
        time.sleep(self.join_s)
        if not ok:
            self._log("wifi", "state: init -> auth (b0)")
            self._log("wifi", "state: auth -> init (8a0)")
            self._log("wifi_cmd", "sta disconnect, s_reconnect...")
            return
        for text in ("state: init -> auth (b0)", "state: auth -> assoc (0)", "state: assoc -> run (10)",
                     f"connected with {ssid}, aid = 1, channel {self.channel}, BW20, bssid = {self.ap_mac}"):
            self._log("wifi", text)
        self._log("wifi_cmd", f"Connected to {ssid} (bssid: {self.ap_mac}, channel: {self.channel})")
        self._log("esp_netif_handlers", f"sta ip: 192.168.10.{10 + self.sensor_id}, mask: 255.255.255.0, "
                                        "gw: 192.168.10.1")
        with self._lock:
            self.connected = True
            self.injected["joins"] += 1
            if self.auto_ping:  # the current firmware pings its gateway as soon as it has an address
                self._log("app_main", "Send ping data to router")
                self.pings.append(self.interval_ms)

    def _wifi_config(self, args: list[str]) -> str | None:
        ssid = password = None
        it = iter(args)
        for a in it:
            if a in ("-s", "--ssid", "-p", "--password"):
                value = next(it, None)
                if value is None:
                    return f'option "{a}" requires an argument'
                if a in ("-s", "--ssid"):
                    ssid = value
                else:
                    password = value
            elif a in ("-d", "--disconnect"):
                with self._lock:
                    self.connected, self.pings = False, []
                return None
            else:
                return f'invalid option "{a}"'
        if ssid:
            self._join(ssid, password)
        return None

    def _sta(self, args: list[str]) -> str | None:
        if not args or len(args) > 2:
            return "missing option <ssid>" if not args else f'unexpected argument "{args[2]}"'
        self._join(args[0], args[1] if len(args) > 1 else None)
        return None

    def _ping(self, args: list[str]) -> str | None:
        interval = 10
        it = iter(args)
        for a in it:
            if a in ("-a", "--abort"):
                with self._lock:
                    self.pings = []
                self._log("ping_cmd", "esp_ping stop", "W")
                return None
            if a in ("-i", "--interval", "-c", "--count", "-h", "--host", "-s", "--size", "-W", "--timeout"):
                value = next(it, None)
                if value is None:
                    return f'option "{a}" requires an argument'
                if a in ("-i", "--interval"):
                    try:
                        interval = max(1, int(value))
                    except ValueError:
                        return f'invalid argument "{value}" to option {a}'
            else:
                return f'invalid option "{a}"'
        self._log("ping_cmd", "ping router ip:192.168.10.11, gw: 192.168.10.1")
        with self._lock:
            self.pings.append(interval)
        return None

    def _query(self, args: list[str]) -> None:
        self._log("wifi_cmd", f"sta mode, connected {self.ssid}" if self.connected else "sta mode, disconnected")

    # -- CSI -------------------------------------------------------------------------------------------

    def _stream(self) -> None:
        while not self._stop.is_set():
            t = self.clock.now()
            if self._reboots_done < len(self.faults.reboot_at) and t >= self.faults.reboot_at[self._reboots_done]:
                self._reboots_done += 1
                self.injected["reboots"] += 1
                self._write(b'CSI_DATA,1234,56789,0,unknown,' + self.ap_mac.encode() + b",-52,11,0,0,0,0")  # cut off
                self._boot()
                continue
            with self._lock:
                on = self.connected and self.csi_on and not self.faults.silent
                rate = sum(1000.0 / i for i in self.pings) if on else 0.0
                if self._collect_until is not None and time.monotonic() >= self._collect_until:
                    self.collect_number, self.taget, self._collect_until = 0, "unknown", None
            if rate <= 0:
                self._next_t = None
                time.sleep(0.01)
                continue
            if self._next_t is None:
                self._next_t = t
            times = []
            while self._next_t <= t and len(times) < 200:
                times.append(self._next_t)
                self._next_t += 1.0 / rate
            if times:
                self._emit(times)
            time.sleep(0.005)

    def _emit(self, times: list[float]) -> None:
        frames = self.source(times)
        out = []
        for frame in frames:
            if frame is None:
                continue  # lost on the radio: the chip never saw it, no sequence number spent
            out.append(self._line_for(frame, self.ap_mac))
            if self.faults.foreign_rate and self._rng.random() < self.faults.foreign_rate:
                self.injected["foreign"] += 1
                out.append(self._line_for(frame, FOREIGN_MAC))
        data = []
        for line in out:
            if self.faults.drop_rate and self._rng.random() < self.faults.drop_rate:
                self.injected["dropped"] += 1
                continue
            if self.faults.glue_rate and self._rng.random() < self.faults.glue_rate:
                self.injected["glued"] += 1
                log = f"W ({self._ms()}) wifi:bcn_timeout,ap_probe_send_start"
                if self._rng.random() < 0.5:
                    line = log + line  # printed without its newline, just before the CSI line
                else:
                    cut = self._rng.randrange(20, len(line) - 10)
                    line = line[:cut] + log + line[cut:]  # another task printed in the middle of the line
            data.append(line)
        self.injected["lines"] += len(data)
        if data:
            self._write(("\n".join(data) + "\n").encode())

    def _line_for(self, frame: CsiFrame, mac: str) -> str:
        with self._lock:
            count = self.count
            self.count += 1
            head = ""
            if count == 0:
                head = f"I ({self._ms()}) app_main: ================ CSI RECV ================\n{HEADER}\n"
            taget_seq, taget = self.collect_number, self.taget
        raw = np.asarray(frame.raw, np.int8)
        return (f"{head}CSI_DATA,{count},{self._ms()},{taget_seq},{taget},{mac},{frame.rssi},{frame.rate},"
                f"{frame.sig_mode},{frame.mcs},{frame.cwb},0,0,0,0,0,0,{frame.noise_floor},0,{frame.channel},"
                f"{frame.secondary_channel},{frame.timestamp % 2**32},0,0,0,{frame.agc_gain or 0},"
                f"{frame.fft_gain or 0},{raw.size},0,\"[{','.join(map(str, raw.tolist()))}]\"")

    def close(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(timeout=2.0)
        for fd in (self._master, self._slave):
            try:
                os.close(fd)
            except OSError:
                pass

