"""Learning curves from run logs: resumed runs do not duplicate steps; a killed run's partial line is tolerated."""

import json

import pytest

from nsmae.errors import DataError
from nsmae.visualization import converged, plot_learning_curves, read_log_json


def _write(path, records, tail=""):
    path.write_text("".join(json.dumps(r) + "\n" for r in records) + tail)


def test_resumed_logs_merge_by_step_and_plot(tmp_path):
    first = [{"mode": "train", "step": s, "epoch": 1, "loss": 10.0 / s, "loss_color": 5.0 / s, "lr": 1e-3}
             for s in (1, 2, 3, 4)]
    # The resumed run restarts from step 3's checkpoint and logs steps 3..5 again.
    second = [{"mode": "train", "step": s, "epoch": 1, "loss": 1.0, "loss_color": 0.5} for s in (3, 4, 5)]
    second.append({"mode": "val", "step": 5, "epoch": 1, "mAP": 0.25})
    _write(tmp_path / "20260101_000000.log.json", first, tail='{"mode": "train", "st')  # killed mid-line
    _write(tmp_path / "20260101_000100.log.json", second)
    series = read_log_json(tmp_path)
    assert series["train"]["loss"] == [(1, 10.0), (2, 5.0), (3, 1.0), (4, 1.0), (5, 1.0)]
    assert "lr" not in series["train"] and series["val"]["mAP"] == [(5, 0.25)]
    out = plot_learning_curves(tmp_path)
    assert out.name == "learning_curves.png" and out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_no_logs_is_a_clear_error(tmp_path):
    with pytest.raises(DataError, match="no \\*.log.json files"):
        read_log_json(tmp_path)
    (tmp_path / "a.log.json").write_text('{"mode": "train"\n{"mode": "train", "step": 1}\n')
    with pytest.raises(DataError, match=r"a.log.json:1: not a JSON object"):
        read_log_json(tmp_path)


def test_curve_hook_replots_at_most_once_per_interval_and_always_at_the_end(tmp_path):
    from types import SimpleNamespace

    from nsmae.runner.hooks import LearningCurveHook

    _write(tmp_path / "20260101_000000.log.json", [{"mode": "train", "step": 1, "epoch": 1, "loss": 1.0}])
    runner = SimpleNamespace(work_dir=tmp_path, epoch=0)
    hook = LearningCurveHook(interval=1, min_interval_s=3600)
    png = tmp_path / "learning_curves.png"
    runner.epoch = 1
    hook.after_train_epoch(runner)  # the first epoch plots
    assert png.is_file()
    png.unlink()
    for e in range(2, 50):  # one-batch epochs: no re-plot within the hour
        runner.epoch = e
        hook.after_train_epoch(runner)
    assert not png.exists()
    hook.after_run(runner)
    assert png.is_file()


def test_only_headline_val_metrics_get_a_panel():
    from nsmae.visualization.curves import headline_val_keys

    keys = ["mAP", "NDS", "mATE", "car_AP", "car_AP_0.5", "car_trans_err", "mIoU", "divider/IoU",
            "divider/IoU@0.5", "drivable_area/best_threshold", "per/AbsRel", "per/RMSE", "bev/delta1"]
    assert headline_val_keys(keys) == ["NDS", "mAP", "mATE", "mIoU", "bev/delta1", "divider/IoU", "per/AbsRel",
                                       "per/RMSE"]
    assert headline_val_keys(keys, limit=3) == ["NDS", "mAP", "mATE"]


def test_converged_reads_only_the_last_fifth():
    # 10 evaluations every 100 steps: the last fifth is steps 800, 900, 1000
    rising = [(100 * i, 0.05 * i) for i in range(1, 11)]
    assert converged(rising) is False  # 0.40 -> 0.50 over the last fifth
    flat_end = [(100 * i, min(0.05 * i, 0.3) + 0.001 * (i % 2)) for i in range(1, 11)]
    assert converged(flat_end) is True  # 0.300 / 0.301 / 0.300: 0.1 point
    assert converged(flat_end, tol=0.0005) is False
    assert converged([(1000, 0.3)]) is None and converged([]) is None
    assert converged([(500, 0.1), (1000, 0.105)]) is None  # only the last evaluation is in the last fifth
