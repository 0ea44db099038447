"""What the web console costs: OSC latency at 120 Hz and markers-only throughput, with ``--web``.

Part ``web`` of ``benchmarks/serve_bench.py`` (``--parts web``), or run alone.
The same runs as that benchmark's figures 1 and 2 (session ``a`` of the
synthetic talker through the whole :class:`StreamServer` into an OSC receiver
in another process), each played in this run three ways:

* baseline: no ``--web``;
* ``--web`` with two headless Chromium pages open on the console (Debian's
  ``chromium`` driven by pip's playwright, as the browser test does: the
  page draws with three.js on the CPU, SwiftShader, so on a small machine the
  browser's drawing competes with the server for the cores);
* ``--web`` with two WebSocket readers (aiohttp, another process) that read
  every message: the server's own cost, without a browser's drawing.

The clients live in one process per kind, started once; in each run they
are told the console's port once it listens and connect, and the server
starts its source only once both are connected (the seconds a page needs
to load three.js do not count). Throughput is the frames out over the time
from that start to the end of the run, by the wall clock (what the operator
gets, the browsers' drawing included where they share the cores) and by the
CPU time of the server's process. The runs are interleaved rounds, every
other one in the reverse order; their medians are compared.

On a machine that other work keeps busy those ratios swing by tens of per
cent from run to run, so each ``--web`` case also prints the console's own
CPU time on the server's loop (its callbacks and the steps of its sends,
timed with ``time.thread_time_ns``) as a share of the server's CPU time: the
throughput the console takes from the server, whatever else the cores run;
and the CPU time of one frame's encoding (the frame timer), which is how
long a frame that arrives meanwhile waits.

Targets (issue 16): OSC latency p99 with the console open < 2 ms;
markers-only throughput reduced by no more than 10 %.

Usage::

    .venv/bin/python benchmarks/serve_bench_web.py [--seconds 20] [--laps 8] [--rounds 3]
        [--clients browser,websocket] [--workdir DIR]
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import io
import math
import multiprocessing as mp
import shutil
import statistics
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
from serve_bench import REPO, Receiver, prepare, truncate_log  # noqa: E402

sys.path.insert(0, str(REPO))
from facestream.calibration.model_file import load_model  # noqa: E402
from facestream.service.config import ServeConfig  # noqa: E402
from facestream.service.server import StreamServer  # noqa: E402
from facestream.service.web_console import WEB_DIR  # noqa: E402

N_CLIENTS = 2
CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
CHROMIUM_ARGS = ["--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader"]
CONNECT_TIMEOUT_S = 60.0  # a page loads three.js and connects in a few seconds on a busy machine


# ------------------------------------------------------------ the clients (child processes)
def _websocket_clients(n: int, conn: Any) -> None:
    """Per run: connect ``n`` readers to the port received, say so, read until told, send counts."""
    import aiohttp

    async def session(port: int) -> list[int]:
        counts = [0] * n
        connected: list[int] = []

        async def reader(i: int, http: aiohttp.ClientSession) -> None:
            url = f"http://127.0.0.1:{port}/ws"  # the console listens already
            async with http.ws_connect(url, max_msg_size=0) as ws:
                connected.append(i)
                if len(connected) == n:
                    conn.send("connected")
                async for msg in ws:
                    if msg.type is not aiohttp.WSMsgType.BINARY:
                        break
                    counts[i] += 1

        async with aiohttp.ClientSession() as http:
            tasks = [asyncio.create_task(reader(i, http)) for i in range(n)]
            await asyncio.get_running_loop().run_in_executor(None, conn.recv)  # "close"
            for task in tasks:
                task.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)
        return counts

    while (port := conn.recv()) is not None:
        conn.send(asyncio.run(session(port)))


def _browser_clients(n: int, conn: Any) -> None:
    """Per run: open ``n`` Chromium pages on the console, say when all are connected, wait
    until told, send the frames each page showed."""
    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        pages = [browser.new_page(viewport={"width": 960, "height": 720}) for _ in range(n)]
        conn.send("started")
        while (port := conn.recv()) is not None:
            deadline = time.monotonic() + CONNECT_TIMEOUT_S
            for page in pages:  # the console listens already
                page.goto(f"http://127.0.0.1:{port}/", wait_until="commit")
            for page in pages:
                page.wait_for_function(
                    "window.faceConsole && window.faceConsole.connected",
                    timeout=max(1.0, deadline - time.monotonic()) * 1000,
                )
            conn.send("connected")
            conn.recv()  # "close": the run is over
            counts = [int(page.evaluate("window.faceConsole.frames")) for page in pages]
            for page in pages:
                page.goto("about:blank")
            conn.send(counts)
        browser.close()


class Clients:
    """Two console clients of one kind (``browser`` or ``websocket``) in another process."""

    def __init__(self, kind: str, n: int = N_CLIENTS) -> None:
        self.kind = kind
        self.n = n
        ctx = mp.get_context("spawn")
        self._conn, child = ctx.Pipe()
        target = _browser_clients if kind == "browser" else _websocket_clients
        self._proc = ctx.Process(target=target, args=(n, child), daemon=True)
        self._proc.start()
        if kind == "browser":
            self._expect("started", CONNECT_TIMEOUT_S)

    def _expect(self, what: str, timeout_s: float) -> Any:
        if not self._conn.poll(timeout_s):
            raise RuntimeError(f"the {self.kind} clients sent nothing in {timeout_s:g} s")
        got = self._conn.recv()
        if what and got != what:
            raise RuntimeError(f"the {self.kind} clients sent {got!r}, not {what!r}")
        return got

    def open(self, port: int) -> None:
        """Tell the clients the console's port (it listens); they connect."""
        self._conn.send(port)

    def connected(self) -> bool:
        """Whether all have connected (said so); never blocks."""
        return bool(self._conn.poll()) and self._expect("connected", 0) == "connected"

    def close_run(self) -> list[int]:
        self._conn.send("close")
        counts: list[int] = self._expect("", CONNECT_TIMEOUT_S)
        return counts

    def close(self) -> None:
        with contextlib.suppress(OSError):  # the process may have ended (its error is printed)
            self._conn.send(None)
        self._proc.join(30)


def browser_missing() -> str | None:
    """Why real browsers cannot be used here, or None."""
    three = WEB_DIR / "node_modules" / "three" / "build" / "three.module.js"
    if not Path(CHROMIUM).is_file():
        return "Debian's chromium is not installed"
    if not three.is_file():
        return "three.js is not installed (npm ci in service/web)"
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        return "pip's playwright is not installed"
    return None


# ------------------------------------------------------------ one run
@dataclass(frozen=True)
class Run:
    seconds: float  # from the sources' start (the clients connected) to the end
    cpu_s: float  # CPU time of the server's process (all its threads) in that time
    p50_ms: float
    p99_ms: float
    max_ms: float
    frames_out: int
    osc_sent: int  # datagrams the OSC sink sent (frames_out less its drops)
    osc_dropped: int
    console_ns: dict[str, list[int]]  # the console's CPU time on the loop, per call or step, ns
    counts: list[int] | None  # messages (websocket) or frames shown (browser) per client

    @property
    def rate(self) -> float:
        return self.frames_out / self.seconds

    @property
    def console_share(self) -> float:
        """The console's CPU time on the loop over the server's process CPU time (0..1)."""
        return sum(sum(v) for v in self.console_ns.values()) * 1e-9 / self.cpu_s

    @property
    def cpu_rate(self) -> float:
        """Frames per CPU second of the server: its own cost, whatever else the cores run."""
        return self.frames_out / self.cpu_s


def _timed(fn: Any, spent_ns: list[int]) -> Any:
    """``fn`` (a callback of the loop), adding the CPU time of each call to ``spent_ns``."""

    def timed(*args: Any) -> Any:
        t0 = time.thread_time_ns()
        try:
            return fn(*args)
        finally:
            spent_ns.append(time.thread_time_ns() - t0)

    return timed


class _TimedSteps:
    """Await ``awaitable``, adding the CPU time of each of its steps on the loop to ``spent_ns``
    (the time it waits, suspended, is not the console's)."""

    def __init__(self, awaitable: Any, spent_ns: list[int]) -> None:
        self.steps = awaitable.__await__()
        self.spent_ns = spent_ns

    def __await__(self) -> Any:
        value: Any = None
        error: BaseException | None = None
        while True:
            t0 = time.thread_time_ns()
            try:
                yielded = self.steps.throw(error) if error is not None else self.steps.send(value)
            except StopIteration as stop:
                self.spent_ns.append(time.thread_time_ns() - t0)
                return stop.value
            except BaseException:
                self.spent_ns.append(time.thread_time_ns() - t0)
                raise
            self.spent_ns.append(time.thread_time_ns() - t0)
            try:
                value, error = (yield yielded), None
            except BaseException as exc:  # a cancellation, passed on to the send
                value, error = None, exc


def _timed_send(fn: Any, spent_ns: list[int]) -> Any:
    """A client's ``send_bytes``, its steps on the loop timed."""

    def timed(*args: Any, **kwargs: Any) -> Any:
        return _TimedSteps(fn(*args, **kwargs), spent_ns)

    return timed


class _ConsoleFirst(StreamServer):
    """The server of these runs: its sources start once the console's clients are connected.

    The console's loop callbacks (``offer_batch``, the frame timer, the health
    timer) and its sends are timed (CPU time of the loop's thread): their sum
    is the time the console held the server's loop.
    """

    clients: Clients | None = None
    sources_started_s = math.nan
    sources_started_cpu_s = math.nan

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.console_ns: dict[str, list[int]] = {}
        if self.web is not None:
            for name in ("offer_batch", "_flush", "_tick"):
                spent = self.console_ns[name] = []
                setattr(self.web, name, _timed(getattr(self.web, name), spent))

    async def start_sinks(self) -> None:
        await super().start_sinks()
        deadline = time.perf_counter() + CONNECT_TIMEOUT_S
        if self.clients is not None and self.web is not None:
            self.clients.open(self.web.port)
            while not self.clients.connected():
                if time.perf_counter() > deadline:
                    raise RuntimeError(f"the {self.clients.kind} clients did not connect")
                await asyncio.sleep(0.01)
            spent = self.console_ns["send_bytes"] = []
            for client in self.web.clients:
                client.ws.send_bytes = _timed_send(client.ws.send_bytes, spent)  # type: ignore[method-assign]
        self.sources_started_s = time.perf_counter()
        self.sources_started_cpu_s = time.process_time()


def run(
    model: Any,
    log: Path,
    osc_port: int,
    *,
    speed: float,
    mesh: bool,
    clients: Clients | None,
    repeat: int = 1,
) -> Run:
    """One server run; ``clients`` None is the baseline (no ``--web``)."""
    cfg = ServeConfig(
        model="bench",
        source=(f"replay://{log}?speed={speed}",),
        osc=(f"127.0.0.1:{osc_port}",),
        status_interval=0,
        mesh=mesh,
        loop_replay=repeat,
        queue_size=4096,
        web="127.0.0.1:0" if clients is not None else None,
    ).validate()
    server = _ConsoleFirst(cfg, model, out=io.StringIO())
    server.clients = clients
    summary = asyncio.run(server.run(install_signals=False))
    seconds = time.perf_counter() - server.sources_started_s
    osc = summary.sinks[f"osc 127.0.0.1:{osc_port}"]
    cpu_s = time.process_time() - server.sources_started_cpu_s
    counts = clients.close_run() if clients is not None else None
    return Run(
        seconds=seconds,
        cpu_s=cpu_s,
        p50_ms=summary.latency_p50_ms,
        p99_ms=summary.latency_p99_ms,
        max_ms=summary.latency_max_ms,
        frames_out=summary.frames_out,
        osc_sent=osc["sent"],
        osc_dropped=osc["dropped"],
        console_ns=server.console_ns,
        counts=counts,
    )


# ------------------------------------------------------------ the part
def _console_time(runs: list[Run]) -> str:
    """The console's own time on the server's loop, over the runs of one case."""

    def q(name: str, p: float) -> str:
        vals = sorted(x for r in runs for x in r.console_ns.get(name, ()))
        return f"{vals[min(len(vals) - 1, int(p * len(vals)))] / 1000:.0f}" if vals else "-"

    share = statistics.median(100 * r.console_share for r in runs)
    return (
        f"the console's own CPU time {share:.1f} % of the server's; a frame's encoding "
        f"(timer) p50 {q('_flush', 0.5)} / p99 {q('_flush', 0.99)} us, a send's step p50 "
        f"{q('send_bytes', 0.5)} / p99 {q('send_bytes', 0.99)} us"
    )


def web_part(
    model: Any,
    log: Path,
    rx: Receiver,
    workdir: Path,
    *,
    seconds: float = 20.0,
    laps: int = 8,
    rounds: int = 3,
    kinds: tuple[str, ...] = ("browser", "websocket"),
) -> dict[str, dict[str, list[Run]]]:
    """Print the figures; return the runs (``{"latency"|"throughput": {label: [Run]}}``)."""
    why = browser_missing()
    if "browser" in kinds and why is not None:
        print(f"    (no browser clients: {why}; WebSocket readers only)")
        kinds = tuple(k for k in kinds if k != "browser")
    cases: list[str | None] = [None, *kinds]
    labels = {None: "baseline, no --web", **{k: f"--web, 2 {k} clients" for k in kinds}}
    short = truncate_log(log, workdir / "web_short.log", seconds)
    opened = {k: Clients(k) for k in kinds}
    out: dict[str, dict[str, list[Run]]] = {"latency": {}, "throughput": {}}
    try:
        print(
            f"\n[web 1] OSC latency at 120 Hz, {seconds:g} s of session a, mesh on demand, "
            f"{rounds} interleaved rounds (median of the rounds' p50 / p99, largest max, ms) ...",
            flush=True,
        )
        lost: dict[str, int] = {}
        for i in range(rounds):
            for kind in cases[:: 1 if i % 2 == 0 else -1]:  # every other round backwards
                r = run(model, short, rx.port, speed=1.0, mesh=True, clients=opened.get(kind or ""))
                out["latency"].setdefault(labels[kind], []).append(r)
                lost[labels[kind]] = lost.get(labels[kind], 0) + r.frames_out - rx.take_count()
        p99_of = {}
        for label, runs in out["latency"].items():
            p50 = statistics.median(r.p50_ms for r in runs)
            p99_of[label] = p99 = statistics.median(r.p99_ms for r in runs)
            every = ", ".join(f"{r.p99_ms:.3f}" for r in runs)
            cpu = statistics.median(100 * r.cpu_s / r.seconds for r in runs)
            shown = f"; per client {runs[-1].counts}" if runs[-1].counts else ""
            print(
                f"    {label:>28}: {p50:.3f} / {p99:.3f} / {max(r.max_ms for r in runs):.3f} "
                f"(p99 of each round {every}); server CPU {cpu:.0f} % of a core; "
                f"frames lost {lost[label]}{shown}"
            )
        base = p99_of[labels[None]]
        for kind in kinds:
            p99 = p99_of[labels[kind]]
            print(
                f"    p99 with {labels[kind]}: {p99:.3f} ms (target < 2 ms), "
                f"{p99 / base:.2f}x the baseline's; {_console_time(out['latency'][labels[kind]])}"
            )
        print(
            f"\n[web 2] markers-only throughput at speed 0, {laps} laps, {rounds} interleaved "
            "rounds (frames/s) ...",
            flush=True,
        )
        received: dict[str, int] = {}
        for i in range(rounds):
            for kind in cases[:: 1 if i % 2 == 0 else -1]:  # every other round backwards
                r = run(
                    model,
                    log,
                    rx.port,
                    speed=0,
                    mesh=False,
                    clients=opened.get(kind or ""),
                    repeat=laps,
                )
                received[labels[kind]] = received.get(labels[kind], 0) + rx.take_count(0.2)
                out["throughput"].setdefault(labels[kind], []).append(r)
        for kind in kinds:
            print(f"    {labels[kind]:>28}: {_console_time(out['throughput'][labels[kind]])}")
        base_runs = out["throughput"][labels[None]]
        for label, runs in out["throughput"].items():
            print(
                f"    {label:>28}: frames out {sum(r.frames_out for r in runs)}, OSC datagrams "
                f"sent {sum(r.osc_sent for r in runs)} (dropped in the sink "
                f"{sum(r.osc_dropped for r in runs)}), received {received[label]}"
            )
        for what, of in (("wall clock", "rate"), ("server's CPU time", "cpu_rate")):
            base_rate = statistics.median(getattr(r, of) for r in base_runs)
            print(f"    frames/s of {what}:")
            for label, runs in out["throughput"].items():
                rates = [getattr(r, of) for r in runs]
                change = 100 * (statistics.median(rates) / base_rate - 1)
                shown = (
                    f"; per client {runs[-1].counts}" if runs[-1].counts and of == "rate" else ""
                )
                print(
                    f"    {label:>28}: median {statistics.median(rates):7.0f}  best "
                    f"{max(rates):7.0f} ({change:+.1f} % of the baseline's median; target no "
                    f"worse than -10 %){shown}"
                )
    finally:
        for clients in opened.values():
            clients.close()
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=20.0, help="seconds played at 120 Hz")
    ap.add_argument("--laps", type=int, default=8, help="laps of the log at speed 0")
    ap.add_argument("--rounds", type=int, default=3, help="interleaved rounds of throughput runs")
    ap.add_argument(
        "--clients",
        default="browser,websocket",
        help="comma-separated kinds of console clients: browser (headless Chromium), websocket",
    )
    ap.add_argument("--workdir", type=Path, default=None, help="where the model and log are kept")
    args = ap.parse_args()
    if not (REPO / "data/synth/a").is_dir():
        print("data/synth/a not found: run 'facestream synth --out data/synth' first")
        return 2
    workdir = args.workdir or Path(tempfile.mkdtemp(prefix="facestream-web-bench-"))
    workdir.mkdir(parents=True, exist_ok=True)
    model_path, log = prepare(workdir)
    model = load_model(model_path)
    rx = Receiver()
    try:
        web_part(
            model,
            log,
            rx,
            workdir,
            seconds=args.seconds,
            laps=args.laps,
            rounds=args.rounds,
            kinds=tuple(k for k in args.clients.split(",") if k),
        )
    finally:
        rx.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
