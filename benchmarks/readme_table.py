"""Rewrite the README's benchmark table from the JSON files the benchmarks wrote: no figure in it that a script
did not print.

``make bench-readme`` runs the kernel benchmarks with the anchors venv (``--json <dir>/<name>.json``) and
``bench_training.py --sizes design --json <dir>/bench_training_design.json``, then this script. Usage::

    python benchmarks/readme_table.py [--dir work_dirs/bench_readme] [--readme README.md] [--check]

Read, in ``--dir``: ``<name>.json`` for each benchmark of :data:`TABLE` (``bench_volume_rendering``,
``bench_bev_pool``, ``bench_voxelize``, ``bench_sparse_conv``, ``bench_embedding``): the payload
``{"benchmark", "meta", "args", "results"}`` of ``benchmarks/_common.py``'s ``write_json``; and
``bench_training_design.json``: the list of rows ``bench_training.py --sizes design --json`` writes. A file whose
shape is not the one its benchmark writes stops the script (exit 2, naming the file and the key); any other
``*.json`` in the folder is ignored with a note on stderr.

Written: only the lines strictly between the marker lines ``<!-- benchmarks:start -->`` and
``<!-- benchmarks:end -->`` of the README (each must appear exactly once, start first; every byte outside them is
kept), atomically (a temporary file in the README's folder, then ``os.replace``). The region holds:

- a comment naming this script and the folder read;
- the machine: the CPU's model name, cores, memory, torch, the threads, the anchor libraries' versions and the
  date (UTC), from each payload's ``meta.machine`` (``_common.machine``); a payload written before that field
  existed gives what its ``meta`` has (``cpu_count``, ``torch``, ``threads``) and says the rest is not recorded.
  Payloads that disagree (another CPU, torch or device) are listed each with its benchmarks;
- the table ``| benchmark | settings | ours | reference | reference / ours |``, one row per benchmark of
  :data:`TABLE` in that order; a benchmark whose JSON is missing gets a row saying "not run" and no figures;
- the other ``benchmarks/bench_*.py`` scripts, named as not in the table (they write no JSON read here).

Formats: every figure as its script prints it, so that each one can be found in that script's output: times of
``bench_volume_rendering`` and ``bench_voxelize`` in ms with 2 decimals (``32.25 ms``), of ``bench_bev_pool`` in ms
with 1 decimal (``412.4 ms``, ``2695.3 ms``) and its bandwidth-floor fraction in whole percent (``13%``; volume
rendering's with 1 decimal, ``15.1%``), of ``bench_sparse_conv`` in s with 3 decimals (``2.655 s``) and its float64
check as ``1.1e-14``, of ``bench_training`` in s per step with 2 decimals (``1.97 s/step``) and samples/s with 3
significant digits, of ``bench_embedding`` in s and GB with 2 decimals. A ratio is the reference's time over ours
(> 1: ours is faster) with 2 decimals and an x (``2.21x``; ``bench_training``: the previous design's step over
today's). Counts have thousands separators (``1,000,000``). A ``--quick`` run (``results.quick``) is marked as a
smoke run in its settings cell.

Exit status: 0 written (``--check``: the region is what it would write), 1 ``--check`` only: the region differs
(a diff is printed), 2 an error: the markers missing, repeated or out of order, the folder missing or holding
none of the files above, a JSON unreadable or not shaped as its benchmark writes it.

Not a benchmark itself (the name does not match ``bench_*.py``, so ``make bench`` skips it). The benchmarks and
their settings: ``docs/benchmarks.md`` and each script's header.
"""

from __future__ import annotations

import argparse
import difflib
import json
import os
import sys
import tempfile
from collections.abc import Callable
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
DEFAULT_DIR = "work_dirs/bench_readme"
START, END = "<!-- benchmarks:start -->", "<!-- benchmarks:end -->"
HEADER = ("benchmark", "settings", "ours", "reference", "reference / ours")


class TableError(Exception):
    """A README or a JSON file that the table cannot be made from (exit status 2)."""


# ------------------------------------------------------------------------------------------------ formats
def fmt_ms(seconds: float, decimals: int = 2) -> str:
    """``32.25 ms`` (milliseconds, ``decimals`` decimals: the scripts print ms whatever the size)."""
    return f"{seconds * 1e3:.{decimals}f} ms"


def fmt_s(seconds: float, decimals: int = 2) -> str:
    return f"{seconds:.{decimals}f} s"


def fmt_ratio(x: float) -> str:
    return f"{x:.2f}x"


def fmt_threads(n) -> str:
    return f"{n} thread{'' if n == 1 else 's'}"


def cell(text: str) -> str:
    return str(text).replace("|", "\\|").replace("\n", " ")


# ------------------------------------------------------------------------------------------------ reading
class Payload:
    """One JSON file and the checked access to its keys (errors name the file and the key path)."""

    def __init__(self, path: Path, data):
        self.path, self.data = path, data
        self._where: dict[int, list[str]] = {}  # id of every dict / list in the payload -> its key path
        todo = [(data, [])]
        while todo:
            node, where = todo.pop()
            if isinstance(node, (dict, list)):
                self._where[id(node)] = where
                items = node.items() if isinstance(node, dict) else enumerate(node)
                todo.extend((v, [*where, str(k)]) for k, v in items)

    def get(self, *keys, obj=None, kind=None, default=...):
        """``obj[k0][k1]...`` (``obj``, a dict or list of this payload, defaults to the whole payload); ``kind``: the
        type(s) it must have. Errors name the key path from the payload's top."""
        cur = self.data if obj is None else obj
        done = list(self._where.get(id(cur), ["..."]))
        for k in keys:
            done.append(str(k))
            if isinstance(cur, dict) and k in cur:
                cur = cur[k]
            elif isinstance(cur, list) and isinstance(k, int) and -len(cur) <= k < len(cur):
                cur = cur[k]
            elif default is not ...:
                return default
            else:
                raise TableError(f"{self.path}: key {'.'.join(done)!r} missing (expected the JSON its benchmark "
                                 f"writes; see that script's write_json call)")
        kinds = () if kind is None else kind if isinstance(kind, tuple) else (kind,)
        if kinds and (not isinstance(cur, kinds) or isinstance(cur, bool) and bool not in kinds):
            raise TableError(f"{self.path}: key {'.'.join(done)!r} is {type(cur).__name__} {str(cur)[:60]!r}, "
                             f"expected {' or '.join(k.__name__ for k in kinds)}")
        return cur

    def num(self, *keys, obj=None) -> float:
        return self.get(*keys, obj=obj, kind=(int, float))


def load(path: Path) -> Payload:
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError) as e:
        raise TableError(f"{path}: cannot be read ({e})") from None
    except json.JSONDecodeError as e:
        raise TableError(f"{path}: not JSON ({e})") from None
    return Payload(path, data)


def common_payload(p: Payload, benchmark: str) -> None:
    """Check the ``write_json`` envelope: a dict with ``benchmark`` (= ``benchmark``), ``meta``, ``results``."""
    if not isinstance(p.data, dict):
        raise TableError(f"{p.path}: a {type(p.data).__name__}, expected the object benchmarks/_common.py's "
                         f"write_json writes ({{'benchmark', 'meta', 'args', 'results'}})")
    got = p.get("benchmark", kind=str)
    if got != benchmark:
        raise TableError(f"{p.path}: holds benchmark {got!r}, expected {benchmark!r} (the file name says which)")
    p.get("meta", kind=dict)
    p.get("results")


def quick_note(p: Payload) -> str:
    return "**`--quick` smoke run** (timings mean little); " if p.get("results", "quick", default=False) else ""


def device_threads(p: Payload, threads=None) -> str:
    n = p.num("meta", "threads") if threads is None else threads
    n = fmt_threads(n[0]) if isinstance(n, list) and len(n) == 1 else (
        ", ".join(str(t) for t in n) + " threads" if isinstance(n, list) else fmt_threads(n))
    return f"{n}; {p.get('meta', 'device', kind=str)}"


# ------------------------------------------------------------------------------------------------ rows
def row_volume_rendering(p: Payload) -> list[str]:
    common_payload(p, "bench_volume_rendering")
    cases = p.get("results", "cases", kind=list)
    if not cases:
        raise TableError(f"{p.path}: key 'results.cases' is empty, expected one case per channel count")
    ours, refs, ratios = [], [], []
    for i in range(len(cases)):
        rows = p.get("results", "cases", i, "rows", kind=dict)
        c = int(p.num("results", "cases", i, "channels"))
        mine = p.get("ours", obj=rows, kind=dict)
        ours.append(f"C={c}: {fmt_ms(p.num('median_s', obj=mine))}, "
                    f"{p.num('floor_fraction', obj=mine):.1%} of the bandwidth floor")
        others = [name for name in rows if name != "ours"]
        refs.append(f"C={c}: " + ", ".join(f"{n} {fmt_ms(p.num(n, 'median_s', obj=rows))}" for n in others))
        ratios.append(f"C={c}: " + ", ".join(f"{n} {fmt_ratio(p.num(n, 'over_ours', obj=rows))}" for n in others))
    first = cases[0]
    repeats = len(p.get("results", "cases", 0, "rows", "ours", "times_s", kind=list))
    settings = (f"{quick_note(p)}R={int(p.num('rays', obj=first)):,} rays x S={int(p.num('samples', obj=first))} "
                f"samples x C={', '.join(str(int(p.num('channels', obj=c))) for c in cases)}, fwd+bwd, checked "
                f"against float64; {repeats} repeats; {device_threads(p)}")
    if "nerfacc" not in p.get("results", "cases", 0, "rows"):
        refs.append("nerfacc not installed")
    return [settings, "; ".join(ours), "; ".join(refs), "; ".join(ratios)]


def row_bev_pool(p: Payload) -> list[str]:
    common_payload(p, "bench_bev_pool")
    methods = p.get("results", "methods", kind=dict)
    mine = next((name for name in methods if name.startswith("ours")), None)
    if mine is None:
        raise TableError(f"{p.path}: no 'ours...' entry in key 'results.methods' (has {sorted(methods)})")
    grid = p.get("results", "grid", kind=list)
    settings = (f"{quick_note(p)}{int(p.num('results', 'points')):,} points x {int(p.num('results', 'channels'))} "
                f"channels -> {' x '.join(str(g) for g in grid)} cells, fwd+bwd; "
                f"{int(p.num('results', 'repeats'))} repeats; {device_threads(p)}")
    ours = (f"{fmt_ms(p.num(mine, 'forward_backward_s', obj=methods), 1)}, "
            f"{p.num('results', 'forward_backward_floor_fraction'):.0%} of the bandwidth floor")
    others = [name for name in methods if name != mine]
    refs = ", ".join(f"{n} {fmt_ms(p.num(n, 'forward_backward_s', obj=methods), 1)}" for n in others)
    ratios = ", ".join(f"{n} {fmt_ratio(p.num(n, 'fwd_bwd_over_ours', obj=methods))}" for n in others)
    return [settings, ours, refs, ratios]


def row_voxelize(p: Payload) -> list[str]:
    common_payload(p, "bench_voxelize")
    rows = p.get("results", "rows", kind=dict)
    repeats = len(p.get("ours", "times_s", obj=rows, kind=list))
    settings = (f"{quick_note(p)}{int(p.num('results', 'points')):,} points, K={int(p.num('results', 'k'))}, at "
                f"most {int(p.num('results', 'max_voxels')):,} voxels; {repeats} repeats; {device_threads(p)}")
    ours = f"{fmt_ms(p.num('ours', 'median_s', obj=rows))} ({int(p.num('results', 'voxels')):,} voxels)"
    others = [name for name in rows if name != "ours"]
    refs = ", ".join(f"{n} {fmt_ms(p.num(n, 'median_s', obj=rows))}" for n in others)
    if "spconv" not in rows:
        refs += ", spconv not installed"
    ratios = ", ".join(f"{n} {fmt_ratio(p.num(n, 'over_ours', obj=rows))}" for n in others)
    return [settings, ours, refs, ratios]


def row_sparse_conv(p: Payload) -> list[str]:
    common_payload(p, "bench_sparse_conv")
    threads = p.get("results", "threads", kind=list)
    encoder = p.get("results", "encoder", kind=dict)
    timings = [("encoder", encoder)]
    real = p.get("results", "real", default=None)
    if real is not None:
        timings.append((f"real sweep ({int(p.num('voxels', obj=real)):,} voxels)", p.get("times", obj=real,
                                                                                          kind=dict)))
    ours, refs, ratios = [], [], []
    for label, times in timings:
        for n, e in times.items():
            where = f"{label}, {fmt_threads(int(n))}"
            ours.append(f"{where}: {fmt_s(p.num('ours', 'median_s', obj=e), 3)}")
            if "spconv" in e:
                refs.append(f"{where}: spconv {fmt_s(p.num('spconv', 'median_s', obj=e), 3)}")
                r = f"{where}: spconv {fmt_ratio(p.num('spconv_over_ours', obj=e))}"
                if "spconv own scatter" in e:
                    refs[-1] += f" (its own scatter-add {fmt_s(p.num('spconv own scatter', 'median_s', obj=e), 3)})"
                    r += f" (its own scatter-add {fmt_ratio(p.num('spconv_own_scatter_over_ours', obj=e))})"
                ratios.append(r)
    layers = p.get("results", "layers", kind=dict, default={})
    lr = [f"{name} {fmt_ratio(p.num('spconv_over_ours', obj=e))}" for name, e in layers.items()
          if "spconv_over_ours" in e]
    if lr:
        ratios.append(f"single layers, {fmt_threads(int(threads[0]))}: " + ", ".join(lr))
    check = p.get("results", "encoder_check", "spconv_vs_ours_float64", default=None)
    if check is not None:
        worst = max(p.num(k, obj=check) for k in ("features", "bev", "grad_input", "grad_params"))
        refs.append(f"float64 check: outputs and the {int(p.num('params', obj=check))} parameter gradients within "
                    f"{worst:.1e} of ours (relative)")
    if not refs:
        refs, ratios = ["spconv not installed"], ["-"]
    repeats = len(p.get("results", "encoder", next(iter(encoder), "1"), "ours", "times_s", kind=list))
    settings = (f"{quick_note(p)}SECOND encoder, paper layout, {int(p.num('results', 'voxels')):,} voxels, fwd+bwd, "
                f"spconv with our weights; {repeats} repeats; "
                f"{device_threads(p, threads=[int(t) for t in threads])}")
    return [settings, "; ".join(ours), "; ".join(refs), "; ".join(ratios)]


def row_embedding(p: Payload) -> list[str]:
    common_payload(p, "bench_embedding")
    best = p.get("results", "best_step_s", kind=dict)
    whole = p.get("results", "whole_step_no_cuts_s", kind=dict)
    steps = len(p.get("results", "every_step_s", kind=list))
    fwd, bwd = p.num("forward", obj=best), p.num("backward", obj=best)
    ours = (f"{fmt_s(fwd + bwd)} per step (forward {fmt_s(fwd)}, backward {fmt_s(bwd)}; one backward, no "
            f"cuts: {fmt_s(p.num('forward', obj=whole) + p.num('backward', obj=whole))}); peak RSS "
            f"{p.num('results', 'peak_rss_gb', 'after_steps'):.2f} GB")
    cuda = p.get("results", "cuda_peak_gb", default=None)
    if cuda is not None:
        ours += f", peak CUDA {p.num('results', 'cuda_peak_gb'):.2f} GB"
    settings = (f"paper-size embedding, real nuScenes keyframe, batch 1, fwd+bwd; best of {steps} timed steps; "
                f"{device_threads(p)}")
    return [settings, ours, "-", "-"]


def row_training_design(p: Payload) -> list[str]:
    if not isinstance(p.data, list):
        raise TableError(f"{p.path}: a {type(p.data).__name__}, expected the list of rows bench_training.py "
                         f"--json writes")
    rows = [r for r in p.data if isinstance(r, dict) and r.get("size") == "design"]
    if not rows:
        raise TableError(f"{p.path}: no row with size 'design' (run bench_training.py --sizes design)")
    for i in range(len(p.data)):
        for key in ("name", "kind", "device"):
            p.get(i, key, kind=str)
        for key in ("batch", "s_per_step", "samples_per_s", "iters"):
            p.num(i, key)
    now = [r for r in rows if r["kind"] == "fine-tune"]
    ours, refs, ratios = [], [], []
    for r in now:
        prev = next((q for q in rows if q["kind"] == "previous" and q["name"] == r["name"]), None)
        ours.append(f"{r['name']}, batch {r['batch']}: {fmt_s(r['s_per_step'])}/step, "
                    f"{r['samples_per_s']:.3g} samples/s")
        if prev is None:
            refs.append(f"{r['name']}: no previous-design row")
            continue
        refs.append(f"{r['name']}: {fmt_s(prev['s_per_step'])}/step")
        ratios.append(f"{r['name']} {fmt_ratio(prev['s_per_step'] / r['s_per_step'])}")
    iters = sorted({int(r["iters"]) for r in rows})
    threads = sorted({int(r["threads"]) for r in rows if isinstance(r.get("threads"), int)})
    thr = (f"{', '.join(map(str, threads))} thread{'' if threads == [1] else 's'}" if threads
           else "threads not recorded in its JSON")
    devices = sorted({str(r["device"]) for r in rows})
    settings = (f"`--sizes design`: the tiny detectors' fine-tuning step (the real training loop), today's heads "
                f"vs the previous design; {', '.join(map(str, iters))} timed step{'' if iters == [1] else 's'}; "
                f"{thr}; {', '.join(devices)}")
    return [settings, "; ".join(ours) or "-", "previous heads: " + "; ".join(refs) if refs else "-",
            "; ".join(ratios) or "-"]


# (script shown in the table, JSON file in --dir, row builder)
TABLE: list[tuple[str, str, Callable[[Payload], list[str]]]] = [
    ("bench_volume_rendering.py", "bench_volume_rendering.json", row_volume_rendering),
    ("bench_bev_pool.py", "bench_bev_pool.json", row_bev_pool),
    ("bench_sparse_conv.py", "bench_sparse_conv.json", row_sparse_conv),
    ("bench_voxelize.py", "bench_voxelize.json", row_voxelize),
    ("bench_embedding.py", "bench_embedding.json", row_embedding),
    ("bench_training.py", "bench_training_design.json", row_training_design),
]


# ------------------------------------------------------------------------------------------------ machine
def machine_of(p: Payload) -> dict | None:
    """What one payload says of its machine (None for a payload without ``meta``: bench_training's rows)."""
    if not isinstance(p.data, dict):
        return None
    meta = p.get("meta", kind=dict)
    m = meta.get("machine") if isinstance(meta.get("machine"), dict) else {}
    packages = m.get("packages") or {}
    device = str(meta.get("device", "cpu"))
    return {
        "cpu": m.get("cpu") or "CPU model not recorded"
        + (f" ({meta['device_name']})" if device == "cpu" and meta.get("device_name") else ""),
        "cores": m.get("cores", meta.get("cpu_count")),
        "memory_gib": m.get("memory_gib"),
        "torch": m.get("torch", meta.get("torch", "?")),
        "device": "" if device == "cpu" else f"{device} {meta.get('device_name', '')}".strip(),
        "packages": ", ".join(f"{k} {v}" for k, v in packages.items() if v and k != "numpy"),
        "date": str(m["date"])[:10] if m.get("date") else None,
        "threads": m.get("threads", meta.get("threads")),
    }


def machine_line(found: dict[str, Payload], sweeps: dict[str, list[int]]) -> str:
    """``Machine: <cpu>, <cores> cores, <mem> GiB; torch ...; threads ...; <anchors>; <date>``, one group per
    distinct (CPU, cores, memory, torch, device, anchor versions), with its benchmarks when there are several."""
    groups: dict[tuple, list[str]] = {}
    threads: dict[tuple, set] = {}
    dates: dict[tuple, set] = {}
    unrecorded = []
    for script, p in found.items():
        m = machine_of(p)
        if m is None:
            unrecorded.append(script)
            continue
        key = (m["cpu"], m["cores"], m["memory_gib"], m["torch"], m["device"], m["packages"])
        groups.setdefault(key, []).append(script)
        threads.setdefault(key, set()).update(sweeps.get(script) or [m["threads"]])
        dates.setdefault(key, set()).add(m["date"])
    parts = []
    for key, scripts in groups.items():
        cpu, cores, mem, torch_version, device, packages = key
        text = f"{cpu}, {cores} cores" + (f", {mem:.0f} GiB" if isinstance(mem, (int, float)) else "")
        text += f"; torch {torch_version}"
        ts = sorted(t for t in threads[key] if t is not None)
        text += f"; {', '.join(map(str, ts))} thread{'' if ts == [1] else 's'}" if ts else ""
        text += f"; {device}" if device else ""
        text += f"; {packages}" if packages else ""
        ds = sorted(d for d in dates[key] if d)
        if ds:
            text += f"; {ds[0]}" + (f" to {ds[-1]}" if ds[-1] != ds[0] else "") + " (UTC)"
        if None in dates[key]:
            text += "; " + ("some dates" if ds else "date") + " not recorded"
        if len(groups) > 1:
            text += " (" + ", ".join(f"`{s}`" for s in scripts) + ")"
        parts.append(text)
    line = ("Machine: " if len(parts) == 1 else "Machines: ") + ". ".join(parts) + "." if parts else ""
    if unrecorded:
        line += (" " if line else "") + ", ".join(f"`{s}`" for s in unrecorded) + " records no machine or threads " \
            "in its JSON" + (" (`make bench-readme` runs it right after the others)." if parts else ".")
    return line


# ------------------------------------------------------------------------------------------------ region
def region(json_dir: Path, shown_dir: str, benchmarks_dir: Path = REPO / "benchmarks") -> list[str]:
    """The lines between the markers (no line ends)."""
    if not json_dir.is_dir():
        raise TableError(f"{json_dir}: no such folder (run `make bench-readme`, or pass --dir)")
    found: dict[str, Payload] = {}
    rows = []
    for script, name, build in TABLE:
        path = json_dir / name
        if not path.is_file():
            rows.append([f"`{script}`", f"not run (no `{name}`)", "-", "-", "-"])
            continue
        p = load(path)
        rows.append([f"`{script}`", *build(p)])
        found[script] = p
    if not found:
        raise TableError(f"{json_dir}: none of {', '.join(name for _, name, _ in TABLE)} there: nothing to tabulate "
                         f"(run `make bench-readme`)")
    known = {name for _, name, _ in TABLE}
    for extra in sorted(json_dir.glob("*.json")):
        if extra.name not in known:
            print(f"readme_table: ignored {extra} (no table row reads it)", file=sys.stderr)
    sweeps = {}
    if "bench_sparse_conv.py" in found:
        sweeps["bench_sparse_conv.py"] = [int(t) for t in found["bench_sparse_conv.py"].get("results", "threads")]
    tabled = {script for script, _, _ in TABLE}
    others = sorted(f.name for f in benchmarks_dir.glob("bench_*.py") if f.name not in tabled)
    lines = [f"<!-- generated by benchmarks/readme_table.py (`make bench-readme`) from {shown_dir}/*.json: edits "
             f"between the markers are overwritten -->", "", machine_line(found, sweeps), "",
             "| " + " | ".join(HEADER) + " |", "|" + " --- |" * len(HEADER)]
    lines += ["| " + " | ".join(cell(c) for c in r) + " |" for r in rows]
    if others:
        lines += ["", "Not in this table (no JSON of theirs is read here; each prints its own figures): "
                  + ", ".join(f"`{o}`" for o in others) + "."]
    return lines + [""]


def split_readme(text: str, readme: Path) -> tuple[str, str, str, str]:
    """(before and the start marker line, the region, the end marker line and after, the line end used)."""
    lines = text.splitlines(keepends=True)
    starts = [i for i, line in enumerate(lines) if line.strip() == START]
    ends = [i for i, line in enumerate(lines) if line.strip() == END]
    for marker, at in ((START, starts), (END, ends)):
        if len(at) != 1:
            raise TableError(f"{readme}: the marker line {marker!r} appears {len(at)} times, expected exactly once "
                             f"(on a line of its own, around the benchmark table)")
    s, e = starts[0], ends[0]
    if e < s:
        raise TableError(f"{readme}: {END!r} (line {e + 1}) comes before {START!r} (line {s + 1})")
    newline = "\r\n" if lines[s].endswith("\r\n") else "\n"
    return "".join(lines[:s + 1]), "".join(lines[s + 1:e]), "".join(lines[e:]), newline


def atomic_write(path: Path, data: bytes) -> None:
    mode = path.stat().st_mode & 0o7777 if path.exists() else 0o644
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, mode)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dir", default=DEFAULT_DIR, help=f"folder of the benchmarks' JSON files (default {DEFAULT_DIR}, "
                    "relative to the repository root)")
    ap.add_argument("--readme", default=str(REPO / "README.md"), help="the README to rewrite (default: the repo's)")
    ap.add_argument("--check", action="store_true",
                    help="write nothing; exit 1 when the README's table differs from what it would write")
    args = ap.parse_args(argv)
    json_dir = Path(args.dir) if Path(args.dir).is_absolute() else REPO / args.dir
    readme = Path(args.readme)
    try:
        try:
            raw = readme.read_bytes()
        except OSError as e:
            raise TableError(f"{readme}: cannot be read ({e})") from None
        text = raw.decode("utf-8")
        head, current, tail, nl = split_readme(text, readme)
        shown = json_dir.resolve()
        shown = shown.relative_to(REPO) if shown.is_relative_to(REPO) else shown
        new = nl.join(region(json_dir, shown.as_posix())) + nl
    except TableError as e:
        print(f"readme_table: {e}", file=sys.stderr)
        return 2
    if args.check:
        if current == new:
            print(f"{readme}: the benchmark table is what {args.dir} gives")
            return 0
        sys.stdout.writelines(difflib.unified_diff(current.splitlines(keepends=True), new.splitlines(keepends=True),
                                                   f"{readme} (now)", f"{readme} (from {args.dir})"))
        print(f"\n{readme}: the benchmark table differs from what {args.dir} gives; `python "
              f"benchmarks/readme_table.py --dir {args.dir}` rewrites it")
        return 1
    if current == new:
        print(f"{readme}: the benchmark table is already what {args.dir} gives")
        return 0
    atomic_write(readme, (head + new + tail).encode("utf-8"))
    print(f"{readme}: benchmark table rewritten from {args.dir} ({len(new.splitlines())} lines)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
