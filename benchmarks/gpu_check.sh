#!/usr/bin/env bash
# gpu_check.sh: the CUDA measurements (training steps with and without bf16, every kernel benchmark) in one prepared run.
#
# What it runs, in this order (each step a separate process under `timeout`):
#   (a) train_fp32, train_bf16: benchmarks/bench_training.py --sizes paper (the paper-size NS-MAE pre-training
#       step and the BEVFusion Swin-T fine-tuning step, the real Runner loop on the nuScenes keyframe), 1 warm-up
#       + 3 timed iterations, --device cuda, --amp none and --amp bf16: s/iter, samples/s, peak RSS, peak GPU
#       memory. They need the keyframe (../shared/data, see below); without it they are recorded as skipped.
#   (b) the kernel benchmarks, all with --device cuda at their default sizes: bench_volume_rendering.py,
#       bench_voxelize.py, bench_bev_pool.py, bench_sparse_conv.py, bench_camera_encoder.py, bench_embedding.py
#       (the last needs the keyframe too).
#   Opt-in (--only train_knobs): bench_training.py --sizes knobs, each memory / speed knob of the paper-size
#   pre-training step (about 8 runs of the step: several minutes).
#
# How long: at most the time budget, 540 s by default (--budget S or GPU_CHECK_BUDGET), so that one call fits
# a 10-minute per-command limit with room to spare. Each step runs under `timeout` with its own cap (ALL_STEPS
# below: 200 s per training run, 60 to 120 s per kernel benchmark), cut to what is left of the budget less 15 s;
# a step that cannot get 30 s (or its whole cap, if smaller) is recorded as skipped. The default steps' caps
# add up to 940 s, so on a slow machine the budget is what stops it; the time on an H100 is not measured yet.
# Without a CUDA device it stops at once (exit 2, a few seconds) with one line saying what torch reports.
#
# Where the JSON goes: the first non-option argument, else $OUT/gpu_check.json when $OUT is set, else
# work_dirs/gpu_check.json. It is rewritten (atomically: a temporary file, then a rename) before the first step
# and after every step, so a step that fails or runs out of time never loses what the others measured:
# "steps" maps every planned step to its status (pending, running, ok, failed, timeout, skipped), exit code,
# wall time, command, the tail of its output and, where the benchmark wrote one, its own JSON ("result").
#
# Usage (from the repository root; nothing is installed, nothing outside the repository is written except the
# ../shared link below and a temporary folder):
#   bash benchmarks/gpu_check.sh [--budget SECONDS] [--only step1,step2] [--list] [JSON_PATH]
# Environment: PYTHON (default .venv/bin/python, else python3 when there is no .venv), GPU_CHECK_BUDGET,
# GPU_CHECK_STEPS (same as --only), GPU_CHECK_THREADS (torch CPU threads of the training runs, default
# min(8, nproc)).
# Data: bench_training's paper cases and bench_embedding read ../shared/data (the nuScenes keyframe and the
# KITTI frames); when that is missing but the repository holds shared/data (a shared/ folder in the checkout
# travels to the lent machine), ../shared is made a link to it.
# Exit status: 0 every step ok, 1 some step failed, timed out or was skipped, 2 no CUDA device (or no torch).

set -u -o pipefail

REPO="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
CALLER_PWD="$PWD"
BUDGET="${GPU_CHECK_BUDGET:-540}"
ONLY="${GPU_CHECK_STEPS:-}"
JSON=""
LIST=0
while [ $# -gt 0 ]; do
    case "$1" in
        --budget) BUDGET="$2"; shift 2 ;;
        --budget=*) BUDGET="${1#*=}"; shift ;;
        --only) ONLY="$2"; shift 2 ;;
        --only=*) ONLY="${1#*=}"; shift ;;
        --list) LIST=1; shift ;;
        -h|--help) sed -n '2,/^$/p' "${BASH_SOURCE[0]}" | sed 's/^# \{0,1\}//'; exit 0 ;;
        -*) echo "gpu_check: unknown option $1 (see --help)" >&2; exit 64 ;;
        *) JSON="$1"; shift ;;
    esac
done
if [ -z "$JSON" ]; then
    if [ -n "${OUT:-}" ]; then JSON="$OUT/gpu_check.json"; else JSON="$REPO/work_dirs/gpu_check.json"; fi
fi
case "$JSON" in /*) ;; *) JSON="$CALLER_PWD/$JSON" ;; esac
case "$BUDGET" in ''|*[!0-9]*) echo "gpu_check: --budget takes whole seconds, not '$BUDGET'" >&2; exit 64 ;; esac
cd "$REPO" || exit 2

# ------------------------------------------------------------------------------------------- the steps
# name | cap in seconds | data it needs (0 none, 1 the nuScenes keyframe, 2 the keyframe and the KITTI frames) |
# script and flags (--json FILE is appended)
THREADS="${GPU_CHECK_THREADS:-$(n=$(nproc 2>/dev/null || echo 2); [ "$n" -gt 8 ] && n=8; echo "$n")}"
TRAIN="benchmarks/bench_training.py --sizes paper --iters 3 --warmup 1 --device cuda --threads $THREADS"
ALL_STEPS=(
    "train_fp32|200|2|$TRAIN --amp none"
    "train_bf16|200|2|$TRAIN --amp bf16"
    "volume_rendering|60|0|benchmarks/bench_volume_rendering.py --device cuda"
    "voxelize|60|0|benchmarks/bench_voxelize.py --device cuda"
    "bev_pool|60|0|benchmarks/bench_bev_pool.py --device cuda"
    "sparse_conv|120|0|benchmarks/bench_sparse_conv.py --device cuda"
    "camera_encoder|120|0|benchmarks/bench_camera_encoder.py --device cuda"
    "embedding|120|1|benchmarks/bench_embedding.py --device cuda"
    "train_knobs|400|2|benchmarks/bench_training.py --sizes knobs --iters 3 --warmup 1 --device cuda --threads $THREADS"
)
DEFAULT="train_fp32,train_bf16,volume_rendering,voxelize,bev_pool,sparse_conv,camera_encoder,embedding"
STEPS=()
IFS=',' read -r -a WANTED <<< "${ONLY:-$DEFAULT}"
for want in "${WANTED[@]}"; do
    found=0
    for s in "${ALL_STEPS[@]}"; do
        if [ "${s%%|*}" = "$want" ]; then STEPS+=("$s"); found=1; fi
    done
    if [ "$found" = 0 ]; then
        echo "gpu_check: unknown step '$want'; steps: $(for s in "${ALL_STEPS[@]}"; do printf '%s ' "${s%%|*}"; done)" >&2
        exit 64
    fi
done
if [ "$LIST" = 1 ]; then
    for s in "${STEPS[@]}"; do IFS='|' read -r n c d cmd <<< "$s"; echo "$n (cap ${c}s): \$PYTHON $cmd --json FILE"; done
    exit 0
fi

# ------------------------------------------------------------------------------------------- the Python
if [ -n "${PYTHON:-}" ]; then
    PY="$PYTHON"
elif [ -x .venv/bin/python ]; then
    PY=.venv/bin/python
else
    PY=python3  # the lent machines: python3 on the PATH holds torch (there is no .venv there)
fi
if ! command -v "$PY" > /dev/null 2>&1; then
    echo "gpu_check: no CUDA device found: no Python to ask torch (PYTHON=$PY is not there)"
    exit 2
fi
export PYTHONPATH="$REPO/plugin:$REPO/benchmarks${PYTHONPATH:+:$PYTHONPATH}"
export PYTHONUNBUFFERED=1
WORK="$(mktemp -d "${TMPDIR:-/tmp}/gpu_check.XXXXXX")"
REC="$WORK/record.py"

# The JSON recorder: every change is a read, a change and an atomic rewrite of the whole file.
cat > "$REC" <<'PYEOF'
import datetime, json, os, sys, tempfile

def now():
    return datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")

def load(path):
    with open(path) as f:
        return json.load(f)

def save(path, doc):
    doc["updated"] = now()
    steps = doc.get("steps", {})
    doc["summary"] = {s: [n for n, v in steps.items() if v["status"] == s]
                      for s in ("ok", "failed", "timeout", "skipped", "running", "pending")}
    d = os.path.dirname(path) or "."
    os.makedirs(d, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".gpu_check.", suffix=".tmp", dir=d)
    with os.fdopen(fd, "w") as f:
        json.dump(doc, f, indent=2)
        f.write("\n")
    os.chmod(tmp, 0o644)
    os.replace(tmp, path)

def tail(path, lines=60, chars=8000):
    try:
        with open(path, errors="replace") as f:
            text = f.read()
    except OSError:
        return []
    return text[-chars:].splitlines()[-lines:]

op, path = sys.argv[1], sys.argv[2]
if op == "init":  # init JSON env_json data_json budget python steps...
    env, data, budget, python = json.loads(sys.argv[3]), json.loads(sys.argv[4]), float(sys.argv[5]), sys.argv[6]
    steps = {}
    for spec in sys.argv[7:]:
        name, cap, needs, cmd = spec.split("|", 3)
        data_needed = {"0": None, "1": "nuScenes keyframe", "2": "nuScenes keyframe + KITTI frames"}[needs]
        steps[name] = {"status": "pending", "cap_s": float(cap), "needs_data": data_needed,
                       "cmd": f"{python} {cmd} --json <file>"}
    save(path, {"check": "nsmae gpu_check (issue Scale, item 5)", "started": now(), "finished": None,
                "status": "running" if env.get("cuda") else "no_cuda", "budget_s": budget, "python": python,
                "env": env, "data": data, "steps": steps})
elif op == "step":  # step JSON name status rc wall timeout log result_json cmd [note]
    name, status, rc, wall, limit, log, result, cmd = sys.argv[3:11]
    note = sys.argv[11] if len(sys.argv) > 11 else ""
    doc = load(path)
    entry = doc["steps"].setdefault(name, {})
    entry.update(status=status, cmd=cmd)
    if status == "running":
        entry["started"] = now()
    if rc != "":
        entry["rc"] = int(rc)
    if wall != "":
        entry["wall_s"] = float(wall)
    if limit != "":
        entry["timeout_s"] = float(limit)
    if note:
        entry["note"] = note
    if log and status != "running":
        entry["log_tail"] = tail(log)
    if result and status != "running":
        try:
            entry["result"] = load(result)
        except (OSError, ValueError) as e:
            entry["result"] = None
            entry.setdefault("note", f"no JSON from the benchmark ({type(e).__name__})")
    save(path, doc)
elif op == "finish":  # finish JSON elapsed [status]
    doc = load(path)
    doc["finished"], doc["elapsed_s"] = now(), float(sys.argv[3])
    bad = [n for n, v in doc["steps"].items() if v["status"] != "ok"]
    doc["status"] = sys.argv[4] if len(sys.argv) > 4 else "ok" if not bad else "partial"
    save(path, doc)
PYEOF

# ------------------------------------------------------------------------------------------- CUDA, or stop
PROBE="$(timeout -k 5 120 "$PY" - <<'PYEOF' 2>&1
import json, os, platform, subprocess, sys
try:
    import torch
except Exception as e:  # noqa: BLE001
    print(f"gpu_check: no CUDA device found: {sys.executable} cannot import torch ({type(e).__name__}: {e})")
    sys.exit(2)
visible = os.environ.get("CUDA_VISIBLE_DEVICES", "<unset>")
if not torch.cuda.is_available():
    why = ""
    try:
        torch.cuda.init()
    except Exception as e:  # noqa: BLE001
        why = f"; torch.cuda.init(): {str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__}"
    print(f"gpu_check: no CUDA device found: torch {torch.__version__} (built for CUDA {torch.version.cuda}) reports "
          f"torch.cuda.is_available() False, device_count {torch.cuda.device_count()}, "
          f"CUDA_VISIBLE_DEVICES={visible}{why}")
    sys.exit(2)
try:
    x = torch.ones(1024, device="cuda")
    assert float((x + 1).sum()) == 2048.0
    torch.cuda.synchronize()
except Exception as e:  # noqa: BLE001
    print(f"gpu_check: no CUDA device found that works: torch {torch.__version__} (CUDA {torch.version.cuda}) sees "
          f"{torch.cuda.device_count()} device(s), but a first kernel failed: {str(e).strip().splitlines()[0]}")
    sys.exit(2)
p = torch.cuda.get_device_properties(0)
env = {"cuda": True, "torch": torch.__version__, "torch_cuda": torch.version.cuda,
       "cudnn": torch.backends.cudnn.version(), "device_count": torch.cuda.device_count(),
       "device_name": torch.cuda.get_device_name(0), "capability": list(torch.cuda.get_device_capability(0)),
       "device_memory_gib": round(p.total_memory / 2**30, 2), "multiprocessors": p.multi_processor_count,
       "bf16_supported": torch.cuda.is_bf16_supported(), "cuda_visible_devices": visible,
       "python": f"{sys.executable} {platform.python_version()}", "host": platform.node(),
       "cpu_count": os.cpu_count()}
try:
    env["nvidia_smi"] = subprocess.run(["nvidia-smi", "--query-gpu=name,driver_version,memory.total,clocks.max.sm",
                                        "--format=csv,noheader"], capture_output=True, text=True,
                                       timeout=20).stdout.strip()
except Exception:  # noqa: BLE001
    env["nvidia_smi"] = None
try:
    env["git_commit"] = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True,
                                       timeout=10).stdout.strip() or None
except Exception:  # noqa: BLE001
    env["git_commit"] = None
print("PROBE " + json.dumps(env))
PYEOF
)"
PROBE_RC=$?
ENV_JSON="$(printf '%s\n' "$PROBE" | sed -n 's/^PROBE //p' | tail -n 1)"
if [ "$PROBE_RC" -ne 0 ] || [ -z "$ENV_JSON" ]; then
    LINE="$(printf '%s\n' "$PROBE" | grep '^gpu_check:' | tail -n 1)"
    [ -z "$LINE" ] && LINE="gpu_check: no CUDA device found: the torch probe with $PY exited $PROBE_RC: $(printf '%s' "$PROBE" | tail -n 1)"
    echo "$LINE"
    ERR_JSON="$("$PY" -c 'import json,sys; print(json.dumps({"cuda": False, "error": sys.argv[1]}))' "$LINE" 2>/dev/null)"
    if [ -n "$ERR_JSON" ]; then
        "$PY" "$REC" init "$JSON" "$ERR_JSON" '{}' "$BUDGET" "$PY" > /dev/null 2>&1  # the same line, in the JSON
    fi
    rm -rf "$WORK"
    exit 2
fi

# ------------------------------------------------------------------------------------------- the data
KEYFRAME=../shared/data/mmdet3d_demo_nuscenes_sample
KITTI=../shared/data/kitti_object_3frames
DATA_NOTE="present"
if [ ! -d "$KEYFRAME" ] || [ ! -d "$KITTI" ]; then
    if [ ! -e ../shared ] && [ -d shared/data/mmdet3d_demo_nuscenes_sample ] && [ -d shared/data/kitti_object_3frames ]; then
        if ln -s "$REPO/shared" ../shared 2> /dev/null; then DATA_NOTE="linked ../shared -> $REPO/shared"
        else DATA_NOTE="missing (could not link ../shared -> $REPO/shared)"; fi
    else
        DATA_NOTE="missing: neither ../shared/data nor ./shared/data holds mmdet3d_demo_nuscenes_sample and kitti_object_3frames"
    fi
fi
HAVE_DATA=0  # 0 nothing, 1 the keyframe, 2 the keyframe and the KITTI frames (bench_paper_configs converts both)
[ -d "$KEYFRAME" ] && HAVE_DATA=1 && [ -d "$KITTI" ] && HAVE_DATA=2
DATA_JSON="$("$PY" -c 'import json,sys; print(json.dumps({"shared_data": sys.argv[1], "note": sys.argv[2]}))' \
    "$(cd "$REPO/.." && pwd)/shared/data" "$DATA_NOTE")"

"$PY" "$REC" init "$JSON" "$ENV_JSON" "$DATA_JSON" "$BUDGET" "$PY" "${STEPS[@]}" || { echo "gpu_check: cannot write $JSON"; exit 1; }
DEVICE="$(printf '%s' "$ENV_JSON" | "$PY" -c 'import json,sys; e=json.load(sys.stdin); print(e["device_name"], "| torch", e["torch"], "| CUDA", e["torch_cuda"])')"
echo "gpu_check: $DEVICE | budget ${BUDGET}s | data: $DATA_NOTE | JSON: $JSON"

CURRENT=""
CURRENT_CMD=""
on_signal() {
    if [ -n "$CURRENT" ]; then
        "$PY" "$REC" step "$JSON" "$CURRENT" timeout "" "" "" "$WORK/$CURRENT.log" "$WORK/$CURRENT.json" \
            "$CURRENT_CMD" "gpu_check itself was stopped during this step" > /dev/null 2>&1
    fi
    "$PY" "$REC" finish "$JSON" "$SECONDS" interrupted > /dev/null 2>&1
    echo "gpu_check: stopped by a signal; $JSON holds what finished"
    rm -rf "$WORK"
    exit 1
}
trap on_signal INT TERM

# ------------------------------------------------------------------------------------------- run
RESERVE=15   # seconds kept for the last JSON write and the kill grace
MIN_STEP=30
FAILED=0
for spec in "${STEPS[@]}"; do
    IFS='|' read -r name cap needs cmd <<< "$spec"
    log="$WORK/$name.log"
    out="$WORK/$name.json"
    full="$PY $cmd --json $out"
    if [ "$needs" -gt "$HAVE_DATA" ]; then
        "$PY" "$REC" step "$JSON" "$name" skipped "" "" "" "" "" "$full" "needs ../shared/data: $DATA_NOTE"
        echo "gpu_check: $name skipped (no keyframe data)"
        FAILED=1
        continue
    fi
    left=$(( BUDGET - SECONDS - RESERVE ))
    limit=$cap
    [ "$left" -lt "$limit" ] && limit=$left
    floor=$MIN_STEP
    [ "$cap" -lt "$floor" ] && floor=$cap
    if [ "$limit" -lt "$floor" ]; then
        "$PY" "$REC" step "$JSON" "$name" skipped "" "" "" "" "" "$full" "out of the time budget (${left}s left of ${BUDGET}s)"
        echo "gpu_check: $name skipped (${left}s of the budget left)"
        FAILED=1
        continue
    fi
    CURRENT="$name"
    CURRENT_CMD="$full"
    "$PY" "$REC" step "$JSON" "$name" running "" "" "$limit" "" "" "$full"
    echo "gpu_check: [$(( SECONDS ))s] $name (at most ${limit}s): $full"
    t0=$SECONDS
    # shellcheck disable=SC2086  # the command's words are split on purpose
    timeout -k 10 "$limit" "$PY" $cmd --json "$out" > "$log" 2>&1 < /dev/null
    rc=$?
    wall=$(( SECONDS - t0 ))
    case "$rc" in
        0) status=ok ;;
        124|137) status=timeout ;;
        *) status=failed ;;
    esac
    # a benchmark that wrote its JSON but exited non-zero (bench_training: a case failed) stays "failed"
    "$PY" "$REC" step "$JSON" "$name" "$status" "$rc" "$wall" "$limit" "$log" "$out" "$full"
    CURRENT=""
    [ "$status" = ok ] || FAILED=1
    echo "gpu_check: $name $status (exit $rc, ${wall}s)"
    tail -n 6 "$log" | sed 's/^/    /'
done

"$PY" "$REC" finish "$JSON" "$SECONDS"
echo "gpu_check: done in ${SECONDS}s; results in $JSON"
rm -rf "$WORK"
exit "$FAILED"
