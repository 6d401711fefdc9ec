"""benchmarks/readme_table.py: the README's benchmark table rewritten from the benchmarks' JSON files.

The payloads in ``payloads/`` are real: written by the benchmarks themselves (``bench_*.json``: the kernel
benchmarks' ``--quick --threads 1`` runs with the anchors venv, so every anchor row is there, with the ``machine``
field of ``benchmarks/_common.py``; ``bench_training_design.json``: a full ``bench_training.py --sizes design``
run; ``bench_voxelize_before_machine_field.json``: a full run written before ``machine`` existed). The
``bench_embedding`` and the multi-thread / real-sweep / no-spconv ``bench_sparse_conv`` payloads are written here,
key for key as those scripts' ``write_json`` calls build them. One test runs ``bench_voxelize.py --quick`` for real
and checks that every figure of its row is one the script printed.
"""

from __future__ import annotations

import copy
import importlib.util
import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
PAYLOADS = Path(__file__).resolve().parent / "payloads"
REAL = ["bench_volume_rendering.json", "bench_bev_pool.json", "bench_sparse_conv.json", "bench_voxelize.json",
        "bench_training_design.json"]

BEFORE = "# Project\n\nSome prose, with a figure: 3.18 s.\n\n## Benchmarks\n\nIntro line.\n\n"
OLD_TABLE = "| benchmark | ours | reference |\n| --- | --- | --- |\n| `bench_x.py` | 412 ms | 1.00x |\n"
AFTER = "\nProse after the table: 49.0 mAP.\n\n## Next section\n\ntext  \n"


def _load():
    spec = importlib.util.spec_from_file_location("readme_table", REPO / "benchmarks" / "readme_table.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


rt = _load()


def readme_text(table: str = OLD_TABLE, nl: str = "\n") -> str:
    text = BEFORE + rt.START + "\n" + table + rt.END + "\n" + AFTER
    return text.replace("\n", nl)


@pytest.fixture
def bench_dir(tmp_path):
    d = tmp_path / "bench_readme"
    d.mkdir()
    for name in REAL:
        shutil.copy(PAYLOADS / name, d / name)
    return d


@pytest.fixture
def readme(tmp_path):
    path = tmp_path / "README.md"
    path.write_text(readme_text())
    return path


def run(readme, bench_dir, *extra):
    return rt.main(["--dir", str(bench_dir), "--readme", str(readme), *extra])


def region(path: Path) -> str:
    text = path.read_text()
    return text.split(rt.START + "\n", 1)[1].split(rt.END, 1)[0]


def rows(path: Path) -> dict[str, list[str]]:
    """The table's rows by script name: the cells after the first."""
    out = {}
    for line in region(path).splitlines():
        m = re.match(r"\| `(bench_\w+\.py)` \| (.*) \|$", line)
        if m:
            out[m.group(1)] = m.group(2).split(" | ")
    return out


def payload(name: str):
    return json.loads((PAYLOADS / name).read_text())


# ------------------------------------------------------------------------------------------------ the table
def test_rows_hold_the_json_figures_formatted_as_the_scripts_print_them(readme, bench_dir):
    assert run(readme, bench_dir) == 0
    r = rows(readme)
    assert list(r) == ["bench_volume_rendering.py", "bench_bev_pool.py", "bench_sparse_conv.py", "bench_voxelize.py",
                       "bench_embedding.py", "bench_training.py"]
    assert all(len(cells) == 4 for cells in r.values()), r

    # volume rendering: ms with 2 decimals, floor fraction with 1, ratio = anchor time / ours
    vr = payload("bench_volume_rendering.json")["results"]["cases"]
    settings, ours, ref, ratio = r["bench_volume_rendering.py"]
    assert settings.startswith("**`--quick` smoke run**")
    assert "R=2,048 rays x S=32 samples x C=3, 32" in settings and "5 repeats; 1 thread; cpu" in settings
    assert ours == "C=3: 3.11 ms, 10.0% of the bandwidth floor; C=32: 7.99 ms, 32.0% of the bandwidth floor"
    assert f"{vr[0]['rows']['ours']['median_s'] * 1e3:.2f} ms" == "3.11 ms"
    assert ref.startswith("C=3: nerfacc 5.48 ms, naive 6.05 ms, naive-cl 5.77 ms, ours-cl 3.95 ms; C=32: nerfacc 23.30")
    assert ratio == ("C=3: nerfacc 1.76x, naive 1.94x, naive-cl 1.86x, ours-cl 1.27x; "
                     "C=32: nerfacc 2.92x, naive 2.60x, naive-cl 1.48x, ours-cl 1.28x")
    nerfacc = vr[1]["rows"]["nerfacc"]
    assert f"nerfacc {nerfacc['median_s'] / vr[1]['rows']['ours']['median_s']:.2f}x" in ratio  # the ratio's meaning

    # bev_pool: fwd+bwd ms with 1 decimal, floor in whole percent
    settings, ours, ref, ratio = r["bench_bev_pool.py"]
    assert "100,000 points x 16 channels -> 180 x 180 cells, fwd+bwd; 3 repeats; 1 thread; cpu" in settings
    assert ours == "18.2 ms, 10% of the bandwidth floor"
    assert ref == ("index_add_ 15.3 ms, scatter_add_ 17.9 ms, cumsum trick (argsort inside) 106.1 ms, "
                   "cumsum trick (order cached) 70.6 ms")
    assert ratio == ("index_add_ 0.84x, scatter_add_ 0.98x, cumsum trick (argsort inside) 5.82x, "
                     "cumsum trick (order cached) 3.87x")

    # sparse conv: s with 3 decimals, spconv's own scatter-add beside it, the float64 check, the single layers
    settings, ours, ref, ratio = r["bench_sparse_conv.py"]
    assert "SECOND encoder, paper layout, 4,000 voxels" in settings and "2 repeats; 1 thread; cpu" in settings
    assert ours == "encoder, 1 thread: 2.655 s"
    assert ref == ("encoder, 1 thread: spconv 3.103 s (its own scatter-add 2.822 s); float64 check: outputs and the "
                   "63 parameter gradients within 1.1e-14 of ours (relative)")
    assert ratio == ("encoder, 1 thread: spconv 1.17x (its own scatter-add 1.06x); single layers, 1 thread: "
                     "SubMConv3d 32->32 k3 0.28x, SparseConv3d 32->64 k3 s2 p1 1.37x")

    settings, ours, ref, ratio = r["bench_voxelize.py"]
    assert "20,000 points, K=10, at most 120,000 voxels; 5 repeats; 1 thread; cpu" in settings
    assert (ours, ref, ratio) == ("5.98 ms (19,745 voxels)", "spconv 8.90 ms, numpy 10.38 ms",
                                  "spconv 1.49x, numpy 1.74x")

    assert r["bench_embedding.py"] == ["not run (no `bench_embedding.json`)", "-", "-", "-"]

    # bench_training --sizes design: s/step with 2 decimals, samples/s with 3 digits, previous / now
    settings, ours, ref, ratio = r["bench_training.py"]
    assert "`--sizes design`" in settings and "20 timed steps" in settings and "threads not recorded" in settings
    assert ours.split("; ")[0] == "tiny BEVFusion (camera + lidar), batch 2: 1.97 s/step, 1.01 samples/s"
    assert "tiny CenterPoint (pillars), batch 4: 2.16 s/step, 1.85 samples/s" in ours
    assert ref.startswith("previous heads: tiny BEVFusion (camera + lidar): 3.56 s/step;")
    assert ratio == ("tiny BEVFusion (camera + lidar) 1.80x; tiny CenterPoint (pillars) 2.08x; "
                     "tiny BEVDet (camera) 3.36x")


def test_the_machine_is_named_from_the_payloads(readme, bench_dir):
    assert run(readme, bench_dir) == 0
    machine = next(line for line in region(readme).splitlines() if line.startswith("Machine"))
    assert machine.startswith("Machine: AMD EPYC, 2 cores, 24 GiB; torch 2.13.0+cpu; 1 thread; spconv 2.3.8, "
                              "nerfacc 0.5.3; 2026-12-22 (UTC).")
    assert "`bench_training.py` records no machine or threads in its JSON" in machine
    assert f"from {bench_dir}/*.json" in region(readme)
    others = next(line for line in region(readme).splitlines() if line.startswith("Not in this table"))
    assert "`bench_mcap.py`" in others and "`bench_voxelize.py`" not in others and "`bench_training.py`" not in others


def test_payloads_that_disagree_are_listed_per_machine_and_old_payloads_say_what_is_missing(readme, bench_dir):
    other = payload("bench_bev_pool.json")
    other["meta"]["machine"].update(cpu="Intel Xeon", cores=16, date="2026-12-30T10:00:00+00:00", threads=8)
    other["meta"]["threads"] = 8
    (bench_dir / "bench_bev_pool.json").write_text(json.dumps(other))
    shutil.copy(PAYLOADS / "bench_voxelize_before_machine_field.json", bench_dir / "bench_voxelize.json")
    assert run(readme, bench_dir) == 0
    machine = next(line for line in region(readme).splitlines() if line.startswith("Machine"))
    assert machine.startswith("Machines: AMD EPYC, 2 cores, 24 GiB;")
    assert "Intel Xeon, 16 cores, 24 GiB; torch 2.13.0+cpu; 8 threads; spconv 2.3.8, nerfacc 0.5.3; 2026-12-30 (UTC) " \
           "(`bench_bev_pool.py`)" in machine
    assert "CPU model not recorded (x86_64), 2 cores; torch 2.13.0+cpu; 1 thread; date not recorded " \
           "(`bench_voxelize.py`)" in machine
    # the old payload's figures are still read: the full run's 18.04 ms / 1.35x / 3.57x
    assert rows(readme)["bench_voxelize.py"][1:] == ["18.04 ms (115,202 voxels)", "spconv 24.33 ms, numpy 64.44 ms",
                                                     "spconv 1.35x, numpy 3.57x"]


def test_handwritten_sparse_conv_threads_real_sweep_and_no_spconv(readme, bench_dir):
    sc = payload("bench_sparse_conv.json")
    enc1 = sc["results"]["encoder"]["1"]
    enc2 = {"ours": {"median_s": 1.5, "times_s": [1.5, 1.6]}, "spconv": {"median_s": 1.92, "times_s": [1.9, 2.0]},
            "spconv_over_ours": 1.28}
    sc["results"]["threads"] = [1, 2]
    sc["results"]["quick"] = False
    sc["results"]["encoder"]["2"] = enc2
    sc["results"]["real"] = {"points": 34688, "voxels": 29000, "check": sc["results"]["encoder_check"],
                             "times": {"1": copy.deepcopy(enc1), "2": copy.deepcopy(enc2)}}
    (bench_dir / "bench_sparse_conv.json").write_text(json.dumps(sc))
    assert run(readme, bench_dir) == 0
    settings, ours, ref, ratio = rows(readme)["bench_sparse_conv.py"]
    assert "smoke run" not in settings and "1, 2 threads; cpu" in settings
    assert ours == ("encoder, 1 thread: 2.655 s; encoder, 2 threads: 1.500 s; real sweep (29,000 voxels), 1 thread: "
                    "2.655 s; real sweep (29,000 voxels), 2 threads: 1.500 s")
    assert "encoder, 2 threads: spconv 1.28x;" in ratio
    assert "real sweep (29,000 voxels), 2 threads: spconv 1.28x" in ratio
    assert "1, 2 threads" in next(line for line in region(readme).splitlines() if line.startswith("Machine"))

    # without spconv (no anchors venv) the script writes ours alone: no anchor figure is made up
    sc["results"]["encoder"] = {"1": {"ours": enc1["ours"]}}
    del sc["results"]["real"], sc["results"]["encoder_check"]
    sc["results"]["threads"] = [1]
    sc["results"]["layers"] = {k: {"ours": v["ours"]} for k, v in sc["results"]["layers"].items()}
    (bench_dir / "bench_sparse_conv.json").write_text(json.dumps(sc))
    assert run(readme, bench_dir) == 0
    assert rows(readme)["bench_sparse_conv.py"][1:] == ["encoder, 1 thread: 2.655 s", "spconv not installed", "-"]


def test_handwritten_embedding_payload(readme, bench_dir):
    meta = payload("bench_voxelize.json")["meta"]
    results = {  # the keys of bench_embedding.py's write_json call
        "params": {"img_backbone": 27_520_314}, "load_s": 3.2, "cross_check": "ok",
        "branches": {"camera": {"forward_s": 2.0, "backward_s": 4.1}},
        "sum_of_parts_s": {"forward": 3.0, "backward": 5.8},
        "best_step_s": {"forward": 3.1, "backward": 5.8}, "whole_step_no_cuts_s": {"forward": 3.3, "backward": 5.9},
        "every_step_s": [8.9, 9.3], "peak_rss_gb": {"after_build": 1.234, "after_steps": 7.056}, "rss_before_gb": 1.1,
        "cuda_before_gb": None, "cuda_peak_gb": None, "outputs": {"bev": [1, 256, 180, 180]}, "grads": {"x": True},
    }
    (bench_dir / "bench_embedding.json").write_text(json.dumps(
        {"benchmark": "bench_embedding", "meta": meta, "args": {"steps": 2}, "results": results}))
    assert run(readme, bench_dir) == 0
    settings, ours, ref, ratio = rows(readme)["bench_embedding.py"]
    assert "best of 2 timed steps; 1 thread; cpu" in settings
    assert ours == ("8.90 s per step (forward 3.10 s, backward 5.80 s; one backward, no cuts: 9.20 s); "
                    "peak RSS 7.06 GB")
    assert (ref, ratio) == ("-", "-")


def test_a_missing_json_leaves_no_stale_row(readme, bench_dir):
    assert run(readme, bench_dir) == 0
    assert "5.98 ms" in region(readme)
    (bench_dir / "bench_voxelize.json").unlink()
    assert run(readme, bench_dir) == 0
    assert rows(readme)["bench_voxelize.py"] == ["not run (no `bench_voxelize.json`)", "-", "-", "-"]
    assert "5.98 ms" not in region(readme) and "19,745" not in region(readme)
    assert "412 ms" not in region(readme)  # the hand-written table is gone too


# ------------------------------------------------------------------------------------------------ the README
@pytest.mark.parametrize("nl", ["\n", "\r\n"])
def test_text_outside_the_markers_is_byte_identical(tmp_path, bench_dir, nl):
    readme = tmp_path / "README.md"
    readme.write_bytes(readme_text(nl=nl).encode())
    os.chmod(readme, 0o640)
    assert run(readme, bench_dir) == 0
    raw = readme.read_bytes()
    start, end = (rt.START + nl).encode(), (rt.END + nl).encode()
    assert raw.startswith(BEFORE.replace("\n", nl).encode() + start)
    assert raw.endswith(end + AFTER.replace("\n", nl).encode())
    inside = raw[len(BEFORE.replace("\n", nl)) + len(start):-len(end + AFTER.replace("\n", nl).encode())]
    assert b"| `bench_voxelize.py` |" in inside and b"| --- |" in inside and b"412 ms" not in inside
    assert inside.count(nl.encode()) == inside.count(b"\n")  # one line end throughout
    assert readme.stat().st_mode & 0o777 == 0o640
    assert sorted(p.name for p in tmp_path.iterdir()) == ["README.md", "bench_readme"]  # no temporary file left
    assert run(readme, bench_dir) == 0 and readme.read_bytes() == raw  # a second run changes nothing


@pytest.mark.parametrize("text, what", [
    (BEFORE + OLD_TABLE + AFTER, "appears 0 times"),
    (BEFORE + rt.START + "\n" + OLD_TABLE + AFTER, f"{rt.END!r} appears 0 times"),
    (BEFORE + rt.START + "\n" + OLD_TABLE + rt.END + "\n" + rt.START + "\n" + AFTER, f"{rt.START!r} appears 2 times"),
    (BEFORE + rt.END + "\n" + OLD_TABLE + rt.START + "\n" + AFTER, "comes before"),
])
def test_missing_repeated_or_swapped_markers_are_refused(tmp_path, bench_dir, capsys, text, what):
    readme = tmp_path / "README.md"
    readme.write_text(text)
    for extra in ([], ["--check"]):
        assert run(readme, bench_dir, *extra) == 2
        err = capsys.readouterr().err
        assert what in err and str(readme) in err, err
        assert readme.read_text() == text


def test_check_mode(readme, bench_dir, capsys):
    before = readme.read_text()
    assert run(readme, bench_dir, "--check") == 1  # the hand-written table differs
    out = capsys.readouterr().out
    assert "differs" in out and "-| `bench_x.py` | 412 ms | 1.00x |" in out
    assert readme.read_text() == before  # --check writes nothing
    assert run(readme, bench_dir) == 0
    assert run(readme, bench_dir, "--check") == 0
    vox = payload("bench_voxelize.json")
    vox["results"]["rows"]["ours"]["median_s"] = 0.00612
    (bench_dir / "bench_voxelize.json").write_text(json.dumps(vox))
    assert run(readme, bench_dir, "--check") == 1
    out = capsys.readouterr().out
    assert "+| `bench_voxelize.py`" in out and "6.12 ms" in out


# ------------------------------------------------------------------------------------------------ bad input
@pytest.mark.parametrize("name, edit, what", [
    ("bench_bev_pool.json", lambda d: d["results"].pop("methods"), "key 'results.methods' missing"),
    ("bench_voxelize.json", lambda d: d["results"]["rows"]["spconv"].update(over_ours="fast"),
     "key 'results.rows.spconv.over_ours' is str 'fast', expected int or float"),
    ("bench_voxelize.json", lambda d: d.update(benchmark="bench_bev_pool"), "holds benchmark 'bench_bev_pool'"),
    ("bench_training_design.json", lambda d: d[1].pop("s_per_step"), "key '1.s_per_step' missing"),
])
def test_a_json_not_shaped_as_its_benchmark_writes_it_is_refused(readme, bench_dir, capsys, name, edit, what):
    data = payload(name)
    edit(data)
    (bench_dir / name).write_text(json.dumps(data))
    before = readme.read_text()
    assert run(readme, bench_dir) == 2
    err = capsys.readouterr().err
    assert what in err and name in err, err
    assert readme.read_text() == before


def test_unreadable_empty_or_missing_folders_are_refused(readme, bench_dir, tmp_path, capsys):
    (bench_dir / "bench_bev_pool.json").write_text('{"benchmark": ')
    assert run(readme, bench_dir) == 2
    assert "bench_bev_pool.json: not JSON" in capsys.readouterr().err
    empty = tmp_path / "empty"
    empty.mkdir()
    (empty / "notes.json").write_text("{}")
    assert run(readme, empty) == 2
    assert "nothing to tabulate" in capsys.readouterr().err
    assert run(readme, tmp_path / "nope") == 2
    assert "no such folder" in capsys.readouterr().err
    assert readme.read_text() == readme_text()


def test_unknown_json_files_are_ignored_with_a_note(readme, bench_dir, capsys):
    (bench_dir / "bench_camera_encoder.json").write_text("[]")
    assert run(readme, bench_dir) == 0
    assert "ignored" in capsys.readouterr().err and "bench_camera_encoder" not in region(readme).split("Not in")[0]


# ------------------------------------------------------------------------------------------------ a real run
def test_every_figure_of_a_real_run_is_one_the_script_printed(tmp_path, readme):
    """bench_voxelize.py --quick for real (a few seconds): each number in its row is in what the script printed."""
    out_dir = tmp_path / "bench_readme"
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=str(REPO / "plugin"))
    r = subprocess.run([sys.executable, str(REPO / "benchmarks" / "bench_voxelize.py"), "--quick", "--threads", "1",
                        "--json", str(out_dir / "bench_voxelize.json")], capture_output=True, text=True, env=env,
                       cwd=REPO, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    assert run(readme, out_dir) == 0
    cells = rows(readme)["bench_voxelize.py"]
    assert cells[1].endswith("voxels)") and "numpy" in cells[2] and cells[3] != "-"
    printed = {n.replace(",", "") for n in re.findall(r"\d[\d,]*(?:\.\d+)?", r.stdout)}
    for number in re.findall(r"\d[\d,]*(?:\.\d+)?", " ".join(cells)):
        assert number.replace(",", "") in printed, (number, cells, r.stdout)
    machine = next(line for line in region(readme).splitlines() if line.startswith("Machine"))
    assert f"{os.cpu_count()} cores" in machine and "1 thread" in machine and "(UTC)" in machine
