"""Demo under load: ``python -m pipeline.demo`` N times with two CPU-bound processes running beside it.

    python bench/demo_load.py [--quick] [--json PATH] [--runs N (10)] [--hogs 2] [--out DIR]
                              [--timeout-s 600] [--fresh-clone [--keep-clone]]

Each run is its own ``python -m pipeline.demo --out <out>/run<i>`` (this interpreter, this checkout), one
after the other, while ``--hogs`` plain Python busy loops (one process each) compete for the CPUs; the
hogs start before the first run and are stopped at the end whatever happens (they also stop by
themselves when this script's process goes away). ``--quick`` is 2 runs. The table gives, per run, the
demo's exit code, the outcome and reason from its ``demo.json``, the wall time, and the frames, paths
and map tiles the drone sent and received; below it ``reached the goal K of N`` and the load average
sampled during the runs (``os.getloadavg``) with the CPU share the hogs actually got, so that the
reader sees the load was there. Every run's ``demo.json``, ``demo.png``, ``demo.out`` (its stdout and
stderr) and ``logs/`` (router and services) stay in ``<out>/run<i>``.

``--fresh-clone`` is a newcomer's checkout: ``git clone`` of this repository's HEAD (committed work
only) into a temporary folder, and every run is ``make demo`` there, so the first run builds ``.venv``
from nothing (under the same load). The venv build time is reported apart (``venv_build_s``: from the
start of the first ``make demo`` to the ``.venv/.stamp-base`` the Makefile writes when the install is
done); that run's ``wall_s`` includes it. After each run the clone's ``runs/demo`` is moved to
``<out>/run<i>``.

JSON keys: ``runs`` (one object per run: ``run``, ``rc``, ``outcome``, ``reason``, ``wall_s``,
``frames``, ``paths``, ``tiles``, ``flown_m``, ``map_queried``, ``map_error``, ``dir``), ``reached``,
``exit_0``, ``n``, ``load_avg`` (``mean_1min``, ``max_1min``, ``samples``, ``cpu_count``, ``hogs``,
``hogs_cpu_share``), ``command``, ``commit``, ``fresh_clone``, ``venv_build_s``.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

HOG = (
    "import os, sys\n"
    "parent = int(sys.argv[1])\n"
    "while os.getppid() == parent:\n"
    "    for _ in range(2_000_000):\n"
    "        pass\n"
)
"""A busy loop that ends when the process that started it is gone (checked about ten times a second)."""


class Hogs:
    """``n`` CPU-bound Python processes; a context manager that always stops them."""

    def __init__(self, n: int):
        self.n = n
        self.procs: list[subprocess.Popen] = []

    def __enter__(self) -> Hogs:
        for _ in range(self.n):
            self.procs.append(
                subprocess.Popen(
                    [sys.executable, "-c", HOG, str(os.getpid())],
                    stdin=subprocess.DEVNULL,
                    stdout=subprocess.DEVNULL,
                    stderr=subprocess.DEVNULL,
                )
            )
        self.t0 = time.monotonic()
        return self

    def cpu_s(self) -> float | None:
        """CPU seconds the hogs have used so far (Linux ``/proc``; None elsewhere)."""
        total = 0.0
        tick = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100
        for p in self.procs:
            try:
                fields = Path(f"/proc/{p.pid}/stat").read_text().rsplit(")", 1)[1].split()
            except (OSError, IndexError):
                return None
            total += (int(fields[11]) + int(fields[12])) / tick  # utime + stime
        return total

    def cpu_share(self) -> float | None:
        """Hog CPU time / (wall time x hogs): 1.0 means each hog had a whole CPU all along."""
        used = self.cpu_s()
        wall = time.monotonic() - self.t0
        if used is None or wall <= 0 or not self.procs:
            return None
        return used / (wall * len(self.procs))

    def __exit__(self, *exc: object) -> None:
        for p in self.procs:
            if p.poll() is None:
                p.terminate()
        for p in self.procs:
            try:
                p.wait(5)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(5)


class LoadSampler(threading.Thread):
    """``os.getloadavg()[0]`` every ``period`` seconds until stopped."""

    def __init__(self, period: float = 5.0):
        super().__init__(daemon=True)
        self.period = period
        self.samples: list[float] = []
        self._stop_event = threading.Event()

    def run(self) -> None:
        while not self._stop_event.wait(self.period):
            self.samples.append(os.getloadavg()[0])

    def stop(self) -> None:
        self._stop_event.set()
        self.join(2 * self.period)


def git(*args: str, cwd: Path = ROOT) -> str:
    return subprocess.run(["git", *args], cwd=cwd, capture_output=True, text=True, check=True).stdout.strip()


def clean_env() -> dict[str, str]:
    """This environment without this checkout's venv (a fresh clone must build and use its own)."""
    env = dict(os.environ)
    venv = env.pop("VIRTUAL_ENV", None)
    env.pop("PYTHONPATH", None)
    env.pop("ZENOH_CONFIG", None)
    drop = {str(ROOT / ".venv" / "bin")} | ({f"{venv}/bin"} if venv else set())
    if sys.prefix != sys.base_prefix:  # run from a venv: its bin/ is not the clone's
        drop.add(str(Path(sys.prefix) / "bin"))
    env["PATH"] = os.pathsep.join(d for d in env.get("PATH", "").split(os.pathsep) if d and d not in drop)
    return env


def run_once(
    argv: list[str], cwd: Path, log: Path, timeout_s: float, env: dict | None = None
) -> tuple[int, float]:
    """Run one demo; its stdout and stderr go to ``log``. Returns (exit code, wall seconds).

    On timeout the demo gets SIGINT (it then stops its services), SIGKILL 30 s later; the exit code
    is then 124.
    """
    log.parent.mkdir(parents=True, exist_ok=True)
    t0 = time.monotonic()
    with open(log, "wb") as f:
        proc = subprocess.Popen(
            argv, cwd=cwd, stdin=subprocess.DEVNULL, stdout=f, stderr=subprocess.STDOUT, env=env
        )
        try:
            rc = proc.wait(timeout_s)
        except BaseException as e:  # the timeout, Ctrl-C or SIGTERM: the demo stops its services first
            proc.send_signal(signal.SIGINT)
            try:
                proc.wait(30)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(10)
            if not isinstance(e, subprocess.TimeoutExpired):
                raise
            rc = 124
            f.write(f"\n[demo_load] timed out after {timeout_s:.0f} s: SIGINT\n".encode())
    return rc, time.monotonic() - t0


def read_run(i: int, rc: int, wall: float, run_dir: Path) -> dict:
    row = {"run": i, "rc": rc, "wall_s": round(wall, 1), "dir": str(run_dir)}
    try:
        s = json.loads((run_dir / "demo.json").read_text())
    except (OSError, ValueError) as e:
        why = "timed out" if rc == 124 else f"no demo.json ({type(e).__name__})"
        return row | {"outcome": "no_json", "reason": why, "frames": None, "paths": None, "tiles": None}
    c = s.get("counters") or {}
    return row | {
        "outcome": s.get("outcome"),
        "reason": s.get("reason", ""),
        "frames": c.get("frames"),
        "paths": c.get("paths"),
        "tiles": c.get("tiles"),
        "flown_m": s.get("flown_m"),
        "map_queried": s.get("map_queried"),
        "map_error": s.get("map_error"),
        "demo_wall_s": s.get("wall_s"),
    }


def last_line(path: Path, prefix: str = "demo: ") -> str:
    try:
        lines = [ln for ln in path.read_text(errors="replace").splitlines() if ln.startswith(prefix)]
    except OSError:
        return ""
    return lines[-1] if lines else ""


def fmt(v, spec: str = "") -> str:
    return "-" if v is None else format(v, spec)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="2 runs instead of 10")
    ap.add_argument("--runs", type=int, default=None, help="number of demo runs (default 10, quick 2)")
    ap.add_argument("--hogs", type=int, default=2, help="CPU-bound processes beside the demo")
    ap.add_argument("--out", default=None, help="folder for run<i>/ (default runs/bench_demo_load/<time>)")
    ap.add_argument(
        "--timeout-s", type=float, default=600.0, help="per run (a fresh clone's first run: +1200)"
    )
    ap.add_argument(
        "--fresh-clone", action="store_true", help="git clone HEAD to a temp folder, `make demo` there"
    )
    ap.add_argument("--keep-clone", action="store_true", help="keep the fresh clone (and its .venv)")
    ap.add_argument("--json", default=None, help="write the runs and the figures to this JSON file")
    args = ap.parse_args(argv)
    n = args.runs or (2 if args.quick else 10)
    out = Path(args.out or ROOT / "runs" / "bench_demo_load" / time.strftime("%Y%m%d-%H%M%S")).resolve()
    out.mkdir(parents=True, exist_ok=True)
    commit = git("rev-parse", "--short", "HEAD")
    dirty = bool(git("status", "--porcelain", "--untracked-files=no"))

    def on_term(signum, frame):  # SIGTERM: unwind so that the hogs and the running demo are stopped
        raise SystemExit(128 + signum)

    signal.signal(signal.SIGTERM, on_term)

    clone: Path | None = None
    tmp: str | None = None
    if args.fresh_clone:
        tmp = tempfile.mkdtemp(prefix="vgf_fresh_clone_")
        clone = Path(tmp) / "vgfnav"
        subprocess.run(["git", "clone", "--quiet", str(ROOT), str(clone)], check=True)
        print(
            f"fresh clone of {commit} in {clone}"
            + (" (this checkout has uncommitted changes: they are NOT in the clone)" if dirty else ""),
            flush=True,
        )
        command = "make demo"
    else:
        command = f"{sys.executable} -m pipeline.demo --out {out}/run<i>"
        print(f"checkout {ROOT} at {commit}" + (" + uncommitted changes" if dirty else ""), flush=True)
    print(
        f"{n} runs of `{command}` beside {args.hogs} CPU hogs on {os.cpu_count()} CPUs; runs in {out}/",
        flush=True,
    )

    rows: list[dict] = []
    venv_build_s: float | None = None
    sampler = LoadSampler()
    share = None
    try:
        with Hogs(args.hogs) as hogs:
            sampler.start()
            for i in range(1, n + 1):
                run_dir = out / f"run{i}"
                if run_dir.exists():
                    shutil.rmtree(run_dir)  # the launcher appends to its logs: start each run clean
                if clone is not None:
                    t_start = time.time()
                    timeout = args.timeout_s + (1200 if i == 1 else 0)
                    rc, wall = run_once(
                        ["make", "demo"], clone, run_dir / "demo.out", timeout, env=clean_env()
                    )
                    stamp = clone / ".venv" / ".stamp-base"
                    if i == 1 and stamp.exists():
                        venv_build_s = round(stamp.stat().st_mtime - t_start, 1)
                    src = clone / "runs" / "demo"
                    if src.exists():
                        for item in src.iterdir():
                            shutil.move(str(item), run_dir / item.name)
                        shutil.rmtree(src)
                else:
                    argv_i = [sys.executable, "-m", "pipeline.demo", "--out", str(run_dir)]
                    rc, wall = run_once(argv_i, ROOT, run_dir / "demo.out", args.timeout_s)
                row = read_run(i, rc, wall, run_dir)
                row["load_1min"] = round(os.getloadavg()[0], 2)
                row["verdict"] = last_line(run_dir / "demo.out")
                rows.append(row)
                print(
                    f"run {i}/{n}: rc {rc} {row['outcome']} {row['reason'] or ''} ({wall:.0f} s, "
                    f"load {row['load_1min']:.1f})".replace("  ", " "),
                    flush=True,
                )
            share = hogs.cpu_share()
    finally:
        sampler.stop()
        if clone is not None and not args.keep_clone and tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)

    reached = sum(r["outcome"] == "success" for r in rows)
    exit0 = sum(r["rc"] == 0 for r in rows)
    samples = sampler.samples
    load = {
        "mean_1min": round(sum(samples) / len(samples), 2) if samples else None,
        "max_1min": round(max(samples), 2) if samples else None,
        "samples": len(samples),
        "cpu_count": os.cpu_count(),
        "hogs": args.hogs,
        "hogs_cpu_share": None if share is None else round(share, 3),
    }

    head = f"{'run':>3} {'rc':>3} {'outcome':<11} {'reason':<44} {'wall s':>7} {'frames':>6} {'paths':>5}"
    print(f"\n{head} {'tiles':>5}")
    for r in rows:
        reason = (r["reason"] or "").replace("\n", " ")
        reason = reason if len(reason) <= 44 else reason[:41] + "..."
        print(
            f"{r['run']:>3} {r['rc']:>3} {r['outcome'] or '-':<11} {reason:<44} {r['wall_s']:>7.1f} "
            f"{fmt(r['frames']):>6} {fmt(r['paths']):>5} {fmt(r['tiles']):>5}"
        )
    print(f"\nreached the goal {reached} of {n} ({reached / n:.0%}); exit code 0 in {exit0} of {n}")
    print(
        f"load average (1 min) during the runs: mean {fmt(load['mean_1min'])}, max {fmt(load['max_1min'])} "
        f"({load['samples']} samples) on {load['cpu_count']} CPUs; the {args.hogs} hogs got "
        + ("-" if share is None else f"{share:.0%}")
        + " of a CPU each"
    )
    if venv_build_s is not None:
        print(f"fresh clone: the venv build took {venv_build_s:.0f} s (in run 1's wall time)")
    for r in rows:
        if r["rc"] != 0:
            print(f"run {r['run']}: {r['verdict'] or r['outcome']}; logs in {r['dir']}/")
    if args.json:
        res = {
            "runs": rows,
            "reached": reached,
            "exit_0": exit0,
            "n": n,
            "load_avg": load,
            "command": command,
            "commit": commit,
            "dirty": dirty,
            "fresh_clone": bool(args.fresh_clone),
            "venv_build_s": venv_build_s,
        }
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(res, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
