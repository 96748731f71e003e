"""Parser and transport throughput: `python bench/bench_parser.py` (prints figures; not a test).
`--tool-only`: just the ESP32-CSI-Tool lines against csiread.

- the per-datagram path a simulated mission runs ~900k times: `format_line` and `parse_line` of one esp-radar
  frame as the simulated sensors make it (104 int8 values), in us per frame of thread CPU time;
- frames/s through SensorClient from three SensorServers on 127.0.0.1 with a lockstep SimClock (wall, and per
  CPU second of the process: all of it runs in one process, as in a mission);
- lines/s of `parse_lines` on the real fixtures, and on 1,000,000 simulated lines per format (made with
  format_line), side by side with `csiread.ESP32` on the same ESP32-CSI-Tool lines (csiread reads a file).
Best of `--repeat` runs, since the machine may be shared. `--datagram-only` skips the batch figures.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from collector.clock import SimClock  # noqa: E402
from collector.csi.frame import CSI_TOOL, ESP_RADAR, FORMATS, CsiFrame  # noqa: E402
from collector.csi.parse import format_line, parse_line, parse_lines  # noqa: E402
from collector.sensors.client import SensorClient  # noqa: E402
from collector.sensors.server import SensorServer  # noqa: E402

FIXTURES = next((p for p in (Path(__file__).resolve().parents[2] / "shared" / "fixtures" / "csi",
                             Path("/work/shared/fixtures/csi")) if p.exists()), Path("/work/shared/fixtures/csi"))


def best(fn, repeat: int) -> float:
    return best2(fn, repeat)[0]


def best2(fn, repeat: int) -> tuple[float, float]:
    """(best wall seconds, best process-CPU seconds): on a shared machine the CPU figure is the fair one."""
    walls, cpus = [], []
    for _ in range(repeat):
        t, c = time.perf_counter(), time.process_time()
        fn()
        walls.append(time.perf_counter() - t)
        cpus.append(time.process_time() - c)
    return min(walls), min(cpus)


def simulated_lines(fmt: str, n: int) -> list[str]:
    rng = np.random.default_rng(0)
    base = []
    for k in range(64):
        csi = (rng.integers(-40, 40, 52) + 1j * rng.integers(-40, 40, 52)).astype(np.complex64)
        frame = CsiFrame(sensor_id=1, seq=k, host_time=k / 50, timestamp=k * 20000, rssi=-57, noise_floor=-96,
                         agc_gain=57, fft_gain=-55, channel=11, secondary_channel=0, cwb=0, first_word_invalid=True,
                         csi=csi, raw=np.zeros(0, np.int8), fmt="synthetic")
        base.append(format_line(frame, fmt))
    return (base * (n // len(base) + 1))[:n]


def csiread_rate(lines: list[str], repeat: int, cpu: bool = False) -> float | None:
    try:
        import csiread
    except ImportError:
        return None
    with tempfile.NamedTemporaryFile("w", suffix=".csv", delete=False) as f:
        f.write("\n".join(lines) + "\n")
        path = f.name
    try:
        def run() -> None:
            data = csiread.ESP32(path, if_report=False)
            data.read()
        wall, cpu_s = best2(run, repeat)
        return len(lines) / (cpu_s if cpu else wall)
    finally:
        Path(path).unlink()


def radar_frame(seq: int) -> CsiFrame:
    """An esp-radar frame shaped like the simulated sensors' (collector/sim/world.py `frame_list`)."""
    rng = np.random.default_rng(seq % 64)
    raw = rng.integers(-90, 90, 104).astype(np.int8)
    return CsiFrame(sensor_id=1, seq=seq, host_time=seq / 50, timestamp=(1_700_000_000 + seq * 20_000) % 2**32,
                    rssi=-57, noise_floor=-96, agc_gain=40, fft_gain=-20, channel=11, secondary_channel=0, cwb=0,
                    first_word_invalid=bool(seq % 2), csi=np.zeros(52, np.complex64), raw=raw, fmt=ESP_RADAR,
                    mac="1a:00:00:00:00:01")


def cpu_us(fn, n: int, repeat: int) -> float:
    """Best thread-CPU microseconds per call (wall time is meaningless on a shared 2-core machine)."""
    best_s = float("inf")
    for _ in range(repeat):
        t = time.thread_time()
        for _ in range(n):
            fn()
        best_s = min(best_s, time.thread_time() - t)
    return best_s / n * 1e6


def udp_rate(n: int) -> tuple[float, float]:
    """(frames/s wall, frames per process-CPU second) through one SensorClient from three SensorServers."""
    clock = SimClock()
    frames = [radar_frame(k) for k in range(64)]  # made once: the figure is the transport's, not the source's
    servers = {sid: SensorServer(sid, lambda seq, t: frames[seq % 64], clock) for sid in (1, 2, 3)}
    client = SensorClient({sid: s.address for sid, s in servers.items()}, clock)
    try:
        t, c = time.perf_counter(), time.process_time()
        t0 = clock.now()
        client.start_capture("bench", n, 50.0)
        while not client.poll() and clock.now() - t0 < n / 50.0 + 10:
            clock.sleep(1 / 50.0)
        result = client.stop_capture()
        dt, dc = time.perf_counter() - t, time.process_time() - c
        frames = sum(st.frames for st in result.stats.values())
        return frames / dt, frames / dc
    finally:
        client.close()
        for s in servers.values():
            s.close()


def datagram_figures(repeat: int, udp_frames: int) -> None:
    frames = [radar_frame(k) for k in range(8)]
    datagrams = [format_line(f, ESP_RADAR).encode("ascii") for f in frames]
    fmt_us = min(cpu_us(lambda f=f: format_line(f, ESP_RADAR), 5000, repeat) for f in frames[:2])
    parse_us = min(cpu_us(lambda d=d: parse_line(d, sensor_id=1, host_time=0.5), 5000, repeat) for d in datagrams[:2])
    print("per datagram (esp-radar, 104 values; thread CPU time):")
    print(f"  format us/frame           {fmt_us:8.2f}")
    print(f"  parse_line us/frame       {parse_us:8.2f}")
    wall, per_cpu = max(udp_rate(udp_frames) for _ in range(repeat))
    print(f"  UDP frames/s through the client (3 sensors x {udp_frames} frames, SimClock lockstep): "
          f"{wall:,.0f} wall, {per_cpu:,.0f} per process-CPU second")


def tool_figures(n_lines: int, repeat: int) -> float | None:
    """ESP32-CSI-Tool fixture rows repeated to n_lines: csiread.ESP32, then parse_lines on 1 and 2 threads."""
    tool_rows = FIXTURES.joinpath("esp32-csi-tool_example.csv").read_text().splitlines()[1:]
    tool_lines = (tool_rows * (n_lines // len(tool_rows) + 1))[: n_lines]
    theirs = csiread_rate(tool_lines, repeat)
    theirs_cpu = csiread_rate(tool_lines, repeat, cpu=True)
    print(f"\nESP32-CSI-Tool fixture rows repeated to {len(tool_lines):,} lines (wall; per process-CPU second):")
    if theirs:
        print(f"  csiread.ESP32           {theirs:>12,.0f} lines/s {theirs_cpu:>12,.0f} lines/CPU-s")
    for threads in (1, 2):
        wall, cpu_s = best2(lambda threads=threads: parse_lines(tool_lines, threads=threads), repeat)
        ours, ours_cpu = len(tool_lines) / wall, len(tool_lines) / cpu_s
        ratio = f"   ratio {ours / theirs:.2f}x wall, {ours_cpu / theirs_cpu:.2f}x CPU" if theirs else ""
        print(f"  parse_lines threads={threads} {ours:>12,.0f} lines/s {ours_cpu:>12,.0f} lines/CPU-s{ratio}")

    return theirs


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--lines", type=int, default=1_000_000)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--udp-frames", type=int, default=2000)
    ap.add_argument("--datagram-only", action="store_true", help="only the per-datagram and UDP figures")
    ap.add_argument("--tool-only", action="store_true", help="only the ESP32-CSI-Tool lines against csiread")
    args = ap.parse_args()

    if not args.tool_only:
        datagram_figures(args.repeat, args.udp_frames)
    if args.datagram_only:
        return
    if args.tool_only:
        tool_figures(args.lines, args.repeat)
        return

    print("real fixtures (lines/s, parse_lines):")
    for path in sorted(FIXTURES.glob("*.csv")):
        text = path.read_text()
        n = len(text.splitlines()) - 1
        print(f"  {path.name:32s} {n:>6d} rows  {n / best(lambda text=text: parse_lines(text), args.repeat):>12,.0f}")

    theirs = tool_figures(args.lines, args.repeat)

    print(f"\nsimulated lines ({args.lines:,} per format, format_line):")
    for fmt in FORMATS:
        lines = simulated_lines(fmt, args.lines)
        rate = len(lines) / best(lambda lines=lines: parse_lines(lines), args.repeat)
        extra = ""
        if fmt == CSI_TOOL and theirs:
            cr = csiread_rate(lines, args.repeat)
            extra = f"   csiread.ESP32 {cr:,.0f} lines/s, ratio {rate / cr:.2f}x"
        print(f"  {fmt:12s} {rate:>12,.0f} lines/s{extra}")
        del lines


if __name__ == "__main__":
    main()
