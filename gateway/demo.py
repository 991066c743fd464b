"""`polar-gateway demo`: emulated devices on real ptys (or a virtual CAN bus), the real drivers,
pipeline, engine and Zenoh, a live progress line, and the estimate beside the truth at the end.

The devices are drivers.emulators fed by align.simulator (scenario S85 by default); time runs
`--speed` times faster than the wall clock (the emulators pace their output that much faster
and the pipeline scales arrival times by the same factor), so the default 10x alignment of
coarse_s + fine_min takes well under a minute.
"""
from __future__ import annotations

import asyncio
import socket
import sys
import time

DEMO_PREFIX = "uuv/demo"


def _endpoint() -> tuple[str, str]:
    """tcp/127.0.0.1:7447 when free (interfaces.md), else another free loopback port."""
    with socket.socket() as s:
        try:
            s.bind(("127.0.0.1", 7447))
            return "tcp/127.0.0.1:7447", ""
        except OSError:
            pass
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    return f"tcp/127.0.0.1:{port}", " (7447 is busy)"


def _config(args, imu_port: str, ref_port: str, endpoint: str, ref_latency_s: float) -> str:
    if args.imu == "can":
        imu = f'''driver = "imu-can"
transport = "can"
port = "{imu_port}"
can_interface = "virtual"'''
    else:
        imu = f'''driver = "stim300"
transport = "serial"
port = "{imu_port}"
baudrate = 921600'''
    return f"""
[site]
latitude_deg = {args.latitude}
longitude_deg = {args.longitude}

[devices.imu]
role = "imu"
{imu}
rate_hz = 200
publish_every = 10           # sensors/imu at a tenth of the rate: the demo runs faster than life

[devices.octans]
role = "attitude_reference"
driver = "octans-nmea"
transport = "serial"
port = "{ref_port}"
baudrate = 115200
rate_hz = 10
latency_s = {ref_latency_s}

[align]
coarse_s = {args.coarse_s}
fine_s = {args.fine_s}

[zenoh]
prefix = "{DEMO_PREFIX}"
listen = ["{endpoint}"]
"""


def _emulators(args, duration_s: float, serial_imu: bool):
    """The emulated devices of one simulator run (drivers.emulators fed by align.simulator)."""
    from align.simulator import Scenario, Simulator
    from drivers.emulators import AttitudeArraySource, ImuArraySource, PtyEmulator
    sim = Simulator(Scenario(lat_deg=args.latitude, lon_deg=args.longitude), args.seed)
    ref = PtyEmulator("octans-nmea", AttitudeArraySource.from_reference(sim.reference(0.0, duration_s), "t_valid"),
                      10.0, {"protocol": "octans_std1"}, speed=args.speed)
    imu = ImuArraySource.from_imu(sim.imu(0.0, duration_s))
    if serial_imu:
        return PtyEmulator("stim300", imu, 200.0, {"datagram": 0x93}, speed=args.speed), ref
    return imu, ref


def _sleep_until(wall_ns: int) -> None:
    delay = (wall_ns - time.time_ns()) / 1e9
    if delay > 0:
        time.sleep(delay)


def _child(args, duration_s: float, conn) -> None:
    """Child process: the serial emulators, off the gateway's GIL (encoding every frame in
    Python costs about 0.15 ms, a third of a core at 10x). Starts at the wall time the parent
    sends (so every device counts sample 0 from the same instant) and ends when the parent
    says so or goes away."""
    imu, ref = _emulators(args, duration_s, serial_imu=args.imu == "serial")
    emus = [ref] + ([imu] if args.imu == "serial" else [])
    conn.send("ready")
    start_ns = conn.recv()
    _sleep_until(start_ns)
    for e in emus:
        e.start()
    conn.send((imu.port if args.imu == "serial" else None, ref.port))
    try:
        while not conn.poll(0.2) and not all(e.done.is_set() for e in emus):
            pass
    except (EOFError, OSError):
        pass
    finally:
        for e in emus:
            e.stop()


class Devices:
    """The emulated IMU and OCTANS; maps gateway times to simulator time."""

    def __init__(self, args, duration_s: float):
        import multiprocessing
        self.args, self.duration_s, self.speed = args, duration_s, args.speed
        self._conn, child_conn = multiprocessing.Pipe()
        # fork: nothing else runs yet (no zenoh session, no loop); the child needs no re-import
        self._proc = multiprocessing.get_context("fork").Process(
            target=_child, args=(args, duration_s, child_conn), daemon=True, name="demo-devices")
        self.can_imu = None
        self.channel = None

    def _recv(self, timeout: float = 30.0):
        if not self._conn.poll(timeout):
            raise RuntimeError("the emulated devices did not start")
        return self._conn.recv()

    def start(self) -> None:
        self._proc.start()
        if self.args.imu == "can":   # a virtual CAN bus only exists inside this process
            from drivers.emulators import CanEmulator
            imu, _ = _emulators(self.args, self.duration_s, serial_imu=False)
            self.channel = f"polar-demo-{time.monotonic_ns()}"
            self.can_imu = CanEmulator(imu, 200.0, speed=self.speed, channel=self.channel)
        self._recv()                                  # the child has built its emulators
        self.t0_ns = time.time_ns() + 200_000_000     # every device starts here
        self._conn.send(self.t0_ns)
        if self.can_imu is not None:
            _sleep_until(self.t0_ns)
            self.can_imu.start()
        self.serial_imu_port, self.ref_port = self._recv()

    @property
    def imu_port(self) -> str:
        return self.channel if self.channel else self.serial_imu_port

    def sim_time(self, wall_ns: int) -> float:
        return (wall_ns - self.t0_ns) / 1e9 * self.speed

    def stop(self) -> None:
        if self.can_imu is not None:
            self.can_imu.stop()
        try:
            self._conn.send("stop")
        except (OSError, ValueError):
            pass
        self._proc.join(5.0)
        if self._proc.is_alive():
            self._proc.kill()


def _wrap(deg: float) -> float:
    return (deg + 180.0) % 360.0 - 180.0


def _errors(st: dict, truth: dict) -> dict:
    out = {}
    for name in ("roll", "pitch", "heading_true", "heading_grid"):
        est = st.get(f"{name}_deg")
        out[name] = None if est is None else _wrap(est - float(truth[f"{name}_deg"][0]))
    return out


def _fmt(v, width=8, digits=3) -> str:
    return f"{'-':>{width}}" if v is None else f"{v:{width}.{digits}f}"


class Progress:
    """The live line: phase, simulated elapsed time, 1-sigma, error against the truth."""

    def __init__(self, pipe, devices, sim, out=sys.stdout):
        self.pipe, self.devices, self.sim, self.out = pipe, devices, sim, out
        self.tty = out.isatty()
        self.last_print = 0.0

    def truth_for(self, st: dict):
        wall = self.pipe.unscale_time(st["imu_time_ns"])
        return self.sim.truth(max(0.0, self.devices.sim_time(wall)))

    def line(self, st: dict) -> str:
        sig = st.get("sigma_deg") or {}
        err = _errors(st, self.truth_for(st)) if st.get("imu_time_ns") else {}
        return (f"{st['phase']:<8} t={st['elapsed_s']:6.1f} s  "
                f"sigma r/p/h={_fmt(sig.get('roll'), 6)}/{_fmt(sig.get('pitch'), 6)}/"
                f"{_fmt(sig.get('heading'), 6)} deg  "
                f"error r/p/h={_fmt(err.get('roll'), 7)}/{_fmt(err.get('pitch'), 7)}/"
                f"{_fmt(err.get('heading_true'), 7)} deg")

    def show(self, final: bool = False) -> None:
        st = self.pipe.last_state
        now = time.monotonic()
        if st is None or (not final and now - self.last_print < (0.25 if self.tty else 2.0)):
            return
        self.last_print = now
        text = self.line(st)
        if self.tty:
            self.out.write("\r" + text + ("\n" if final else ""))
        else:
            self.out.write(text + "\n")
        self.out.flush()


def table(st: dict, truth: dict) -> str:
    """Estimate, truth, 1-sigma and error of the final state."""
    sig = st.get("sigma_deg") or {}
    rows = [("roll [deg]", "roll", "roll"), ("pitch [deg]", "pitch", "pitch"),
            ("heading true [deg]", "heading_true", "heading"),
            ("heading grid [deg]", "heading_grid", "heading")]
    lines = [f"{'':<20}{'estimate':>12}{'truth':>12}{'1-sigma':>10}{'error':>10}"]
    for label, name, s in rows:
        est, tru = st.get(f"{name}_deg"), float(truth[f"{name}_deg"][0])
        err = None if est is None else _wrap(est - tru)
        lines.append(f"{label:<20}{_fmt(est, 12, 4)}{tru:12.4f}{_fmt(sig.get(s), 10, 4)}{_fmt(err, 10, 4)}")
    for label, key, unit in (("gyro bias", "gyro_bias_dph", "deg/h"), ("accel bias", "accel_bias_ug", "ug")):
        est = st.get(key)
        tru = [float(x) for x in truth[key]]
        for i, axis in enumerate("xyz"):
            e = None if est is None else est[i]
            lines.append(f"{label + ' ' + axis + ' [' + unit + ']':<20}{_fmt(e, 12, 4)}{tru[i]:12.4f}"
                         f"{'-':>10}{_fmt(None if e is None else e - tru[i], 10, 4)}")
    return "\n".join(lines)


async def _run(args, cfg, parsers, engine, devices, sim, duration_s: float) -> dict:
    from gateway.cli import _serve
    box: dict = {}

    def on_pipeline(pipe, stop):
        box["pipe"] = pipe
        box["task"] = asyncio.ensure_future(_watch(pipe, stop, devices, sim, duration_s))

    await _serve(cfg, parsers, engine, time_scale=args.speed, on_pipeline=on_pipeline)
    if "task" in box:
        box["task"].cancel()
    return box


async def _watch(pipe, stop, devices, sim, duration_s: float) -> None:
    progress = Progress(pipe, devices, sim)
    while not stop.is_set():
        await asyncio.sleep(0.1)
        progress.show()
        st = pipe.last_state
        sim_now = devices.sim_time(time.time_ns())
        if pipe.results or sim_now > duration_s + 2.0 or (st and st["phase"] == "failed"):
            break
    progress.show(final=True)
    stop.set()


def main(args) -> int:
    from align.simulator import Scenario, Simulator
    from gateway.config import parse_config_text
    from gateway.pipeline import build_parsers, make_engine

    if args.speed <= 0 or args.speed > 100:
        return _fail("demo: --speed must be within (0, 100]", 2)
    if not -90.0 <= args.latitude <= 90.0:
        return _fail("demo: --latitude must be within [-90, 90]", 2)
    sim = Simulator(Scenario(lat_deg=args.latitude, lon_deg=args.longitude), args.seed)
    duration = args.duration if args.duration else args.coarse_s + args.fine_s
    endpoint, note = (args.listen, "") if args.listen else _endpoint()
    devices = Devices(args, duration + 5.0)
    devices.start()
    try:
        # the emulators send each OCTANS cycle at its validity time: no latency to remove
        cfg = parse_config_text(_config(args, devices.imu_port, devices.ref_port, endpoint, 0.0))
        parsers, engine = build_parsers(cfg), make_engine(cfg)
        print(f"polar-gateway demo: rocking scenario at {args.latitude:g} deg, {args.speed:g}x time, "
              f"IMU {cfg.imu.driver} on {devices.imu_port}, OCTANS on {devices.ref_port}")
        print(f"Zenoh: {endpoint}{note}, prefix {DEMO_PREFIX} "
              f"(polar-gateway listen --connect {endpoint} --prefix {DEMO_PREFIX})")
        box = asyncio.run(_run(args, cfg, parsers, engine, devices, sim, duration))
    finally:
        devices.stop()
    pipe = box.get("pipe")
    st = (pipe.results[-1] if pipe and pipe.results else pipe.last_state) if pipe else None
    if st is None or not st.get("imu_time_ns"):
        return _fail("demo: no alignment state was produced (no IMU data reached the engine)")
    truth = Progress(pipe, devices, sim).truth_for(st)
    print()
    print(f"final state: {st['phase']} after {st['elapsed_s']:.1f} s of IMU data"
          + (f" ({st['reason']})" if st.get("reason") else ""))
    print(table(st, truth))
    if st["phase"] != "aligned":
        return _fail(f"demo: alignment did not complete (phase {st['phase']})")
    return 0


def _fail(msg: str, code: int = 1) -> int:
    print(f"polar-gateway: {msg}", file=sys.stderr)
    return code
