"""Fast Downward against `nesypr solve`, problem by problem (run through run.sh).

For every problem of the chosen suites, four subprocesses, one after the other:
  FD  --alias lama-first                 vs  nesypr solve            (satisficing)
  FD  --search "astar(lmcut())"          vs  nesypr solve --optimal  (optimal)
FD's LM-cut does not support VirtualHome's conditional effects and axioms (exit code
34); there FD's optimal reference is `astar(blind())`, recorded as such.
Each run's wall time (perf_counter around the subprocess, process start included) and
CPU time (user+sys of the child) are recorded with its plan length and exit code.
Writes bench/results/planner.json and bench/results/planner.md.
"""

import argparse
import datetime
import fcntl
import json
import os
import platform
import re
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
ASSETS = Path(os.environ.get("NESYPR_ASSETS", ROOT / "assets"))
# run.sh copies the fresh build here, so that a rebuild during a run cannot swap the binary.
NESYPR = Path(sys.prefix) / "nesypr"
FD = Path(sys.prefix) / "lib" / f"python{sys.version_info.major}.{sys.version_info.minor}" / \
    "site-packages" / "up_fast_downward" / "downward" / "fast-downward.py"
TIMEOUT = 120


def suites(names):
    out = []
    for d in ["minecraft", "rearrangement", "glibrearrangement"]:
        for s in [d, d + "_test"]:
            if names and d not in names:
                continue
            probs = sorted((ASSETS / "pddlgym" / s).glob("*.pddl"))
            out.append((s, ASSETS / "pddlgym" / f"{d}.pddl", probs))
    if not names or "virtualhome" in names:
        probs = sorted((ASSETS / "virtualhome" / "problem_pddl").glob("*/*.pddl"))
        out.append(("virtualhome", ASSETS / "virtualhome" / "virtualhome.pddl", probs))
    return out


def timed(cmd, cwd):
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    try:
        p = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, timeout=TIMEOUT)
        rc, out = p.returncode, p.stdout
    except subprocess.TimeoutExpired:
        rc, out = "timeout", ""
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return rc, out, wall, cpu


def plan_length(text):
    return sum(1 for line in text.splitlines() if line.strip().startswith("("))


def run_fd(domain, problem, search_args):
    with tempfile.TemporaryDirectory() as tmp:
        plan = Path(tmp) / "sas_plan"
        cmd = [sys.executable, str(FD), "--plan-file", str(plan)]
        if search_args[0] == "--alias":
            cmd += search_args + [str(domain), str(problem)]
        else:
            cmd += [str(domain), str(problem)] + search_args
        rc, out, wall, cpu = timed(cmd, tmp)
        length = plan_length(plan.read_text()) if rc == 0 and plan.exists() else None
        exp = re.findall(r"Expanded (\d+) state", out)
        return {"rc": rc, "length": length, "wall_s": wall, "cpu_s": cpu,
                "expanded": int(exp[-1]) if exp else None}


def run_ours(domain, problem, args):
    rc, out, wall, cpu = timed([str(NESYPR), "solve", *args, str(domain), str(problem)], ROOT)
    exp = re.search(r"; expanded (\d+) states", out)
    total = re.search(r"total ([0-9.]+) ms", out)
    return {"rc": rc, "length": plan_length(out) if rc == 0 else None, "wall_s": wall,
            "cpu_s": cpu, "expanded": int(exp.group(1)) if exp else None,
            "in_process_s": float(total.group(1)) / 1e3 if total else None}


def machine():
    try:
        lscpu = subprocess.run(["lscpu"], capture_output=True, text=True).stdout
        model = re.search(r"Model name:\s*(.+)", lscpu).group(1).strip()
    except (OSError, AttributeError):
        model = platform.processor()
    return f"{model}, {os.cpu_count()} logical CPUs"


def git(*args):
    return subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True).stdout.strip()


def fmt_len(x):
    return "-" if x is None else str(x)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--every", type=int, default=1, help="take every k-th problem of a suite")
    ap.add_argument("--suites", nargs="*", default=[],
                    help="minecraft rearrangement glibrearrangement virtualhome (default: all)")
    ap.add_argument("--merge", action="store_true",
                    help="keep the recorded rows of the suites not run (a run in parts, which "
                         "may run at the same time: each write merges under a lock)")
    ap.add_argument("--render", action="store_true",
                    help="only rewrite planner.md from the recorded planner.json")
    a = ap.parse_args()
    out = ROOT / "bench" / "results"
    if a.render:
        d = json.loads((out / "planner.json").read_text())
        (out / "planner.md").write_text(markdown(runs_of(d["meta"]), d["problems"]))
        return
    run = {
        "machine": machine(),
        "commit": git("rev-parse", "HEAD") + (" (dirty)" if git("status", "--porcelain", "--untracked-files=no") else ""),
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "load_average_at_start": os.getloadavg(),
        "fast_downward": "up-fast-downward==1.0.0 (Fast Downward 26.6)",
        "every": a.every,
        "command": "bench/planner/run.sh " + " ".join(sys.argv[1:]),
    }
    chosen = suites(a.suites)
    run["suites"] = [s for s, _, _ in chosen]
    run["id"] = f"{run['date']} {'+'.join(run['suites'])}"
    rows = []
    out.mkdir(parents=True, exist_ok=True)
    for suite, domain, probs in chosen:
        for prob in probs[::a.every]:
            name = f"{suite}/{prob.name}" if suite != "virtualhome" else \
                f"virtualhome/{prob.parent.name}/{prob.name}"
            r = {"suite": suite, "problem": name, "run": run["id"]}
            r["fd_lama"] = run_fd(domain, prob, ["--alias", "lama-first"])
            r["ours_gbfs"] = run_ours(domain, prob, [])
            fd_opt = run_fd(domain, prob, ["--search", "astar(lmcut())"])
            fd_opt["config"] = "astar(lmcut())"
            if fd_opt["rc"] == 34:
                fd_opt = run_fd(domain, prob, ["--search", "astar(blind())"])
                fd_opt["config"] = "astar(blind())"
            r["fd_optimal"] = fd_opt
            r["ours_optimal"] = run_ours(domain, prob, ["--optimal"])
            rows.append(r)
            print(f"{name}: FD lama {r['fd_lama']['wall_s']:.2f}s ours {r['ours_gbfs']['wall_s']*1e3:.1f}ms"
                  f" | opt FD {fmt_len(fd_opt['length'])} {fd_opt['wall_s']:.2f}s"
                  f" ours {fmt_len(r['ours_optimal']['length'])} {r['ours_optimal']['wall_s']:.2f}s",
                  flush=True)
            # Written after every problem, so that an interrupted run keeps what it measured.
            save(out, run, rows, a.merge)


def save(out, run, rows, merge):
    """Writes planner.json and planner.md: `rows` of `run`, with (under `merge`) the rows
    of the other suites as recorded, read again under a lock so parts can run at once."""
    with open(Path(sys.prefix) / "planner-results.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        kept, runs = [], []
        if merge and (out / "planner.json").exists():
            d = json.loads((out / "planner.json").read_text())
            kept = [r for r in d["problems"] if r["suite"] not in run["suites"]]
            used = {r.get("run", LEGACY) for r in kept}
            runs = [r for r in runs_of(d["meta"]) if r["id"] in used]
        runs.append(run)
        order = {s: i for i, (s, _, _) in enumerate(suites([]))}
        all_rows = sorted(kept + rows, key=lambda r: order[r["suite"]])
        tmp = out / "planner.json.tmp"
        tmp.write_text(json.dumps({"meta": {"runs": runs}, "problems": all_rows}, indent=1))
        tmp.replace(out / "planner.json")
        (out / "planner.md").write_text(markdown(runs, all_rows))


LEGACY = "legacy"


def runs_of(meta):
    """The runs a results file was measured in (one, without `runs`, in older files)."""
    if "runs" in meta:
        return meta["runs"]
    return [dict(meta, suites=["(all)"], id=LEGACY)]


def markdown(runs, rows):
    lines = ["# Planner benchmark: nesypr solve vs Fast Downward", ""]
    for run in runs:
        lines += [f"- suites {', '.join(run['suites'])}: commit {run['commit']}, {run['date']}, "
                  f"load average at start {[round(x, 2) for x in run['load_average_at_start']]}, "
                  f"one problem in every {run['every']}, `{run['command']}`"]
    lines += [f"- machine: {runs[0]['machine']}", f"- baseline: {runs[0]['fast_downward']}", "",
              "Wall time is per subprocess, process start included; CPU is the child's user+sys.",
              "Satisficing: FD `--alias lama-first` vs `nesypr solve` (lazy GBFS, h_FF, preferred",
              "operators). Optimal: FD `astar(lmcut())` (`astar(blind())` on VirtualHome, where FD's",
              "LM-cut refuses conditional effects) vs `nesypr solve --optimal` (A*, LM-cut).", "",
              "| suite | problems | FD lama wall s | ours wall s | ratio | CPU FD / ours s | ours slower than FD | FD opt wall s | ours opt wall s | ours opt slower than FD opt | optimal lengths equal / FD finished |",
              "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    suites = []
    for r in rows:
        if r["suite"] not in suites:
            suites.append(r["suite"])
    def fd_finished(r):
        return r["fd_optimal"]["rc"] in (0, 11, 12)

    def differ(r):
        return fd_finished(r) and r["fd_optimal"]["length"] != r["ours_optimal"]["length"]

    all_equal = not any(differ(r) for r in rows)
    unfinished = [r["problem"] for r in rows if not fd_finished(r)]
    for s in suites + ["all"]:
        rs = [r for r in rows if s == "all" or r["suite"] == s]
        fd = sum(r["fd_lama"]["wall_s"] for r in rs)
        us = sum(r["ours_gbfs"]["wall_s"] for r in rs)
        fdc = sum(r["fd_lama"]["cpu_s"] for r in rs)
        usc = sum(r["ours_gbfs"]["cpu_s"] for r in rs)
        slower = sum(1 for r in rs if r["ours_gbfs"]["wall_s"] > r["fd_lama"]["wall_s"])
        fdo = sum(r["fd_optimal"]["wall_s"] for r in rs)
        uso = sum(r["ours_optimal"]["wall_s"] for r in rs)
        oslower = sum(1 for r in rs if r["ours_optimal"]["wall_s"] > r["fd_optimal"]["wall_s"])
        eq = sum(1 for r in rs if fd_finished(r) and not differ(r))
        done = sum(1 for r in rs if fd_finished(r))
        lines.append(f"| {s} | {len(rs)} | {fd:.2f} | {us:.3f} | {fd / max(us, 1e-9):.0f}x | "
                     f"{fdc:.2f} / {usc:.3f} | {slower} | {fdo:.2f} | {uso:.3f} | {oslower} | {eq} / {done} |")
    lines += ["", "Our optimal plan lengths equal Fast Downward's on every problem where Fast Downward "
              "finished: " + ("**yes**." if all_equal else "**no** (see the rows marked ✗)."),
              "Unsolvable problems (no plan; `-` lengths) count as equal when both planners say so.",
              f"Fast Downward's optimal search did not finish within {TIMEOUT} s on "
              f"{len(unfinished)} problem(s)" + (": " + ", ".join(unfinished) if unfinished else "")
              + " (marked ?).", "",
              "## Per problem", "",
              "| problem | FD lama s | len | ours s | len | FD opt config | FD opt s | len | ours opt s | len | |",
              "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        fl, ug, fo, uo = r["fd_lama"], r["ours_gbfs"], r["fd_optimal"], r["ours_optimal"]
        mark = "✗" if differ(r) else ("?" if not fd_finished(r) else "")
        lines.append(f"| {r['problem']} | {fl['wall_s']:.3f} | {fmt_len(fl['length'])} | {ug['wall_s']:.4f} | "
                     f"{fmt_len(ug['length'])} | {fo['config']} | {fo['wall_s']:.3f} | {fmt_len(fo['length'])} | "
                     f"{uo['wall_s']:.4f} | {fmt_len(uo['length'])} | {mark} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
