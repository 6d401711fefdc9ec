"""test.py on a detector: metrics, the nuScenes submission file the metric writes (and its CLI accepts), and
one PNG per sample with the boxes drawn (--show-dir)."""

import json
from pathlib import Path

import torch

from nsmae import register_all_modules
from nsmae.apis import build_dataset, build_model
from nsmae.config import Config
from nsmae.evaluation.nuscenes import evaluate_nuscenes
from nsmae.runner import Runner
from nsmae.runner.checkpoint import atomic_torch_save

REPO = Path(__file__).resolve().parents[2]
register_all_modules()


def test_test_py_writes_submission_and_detection_images(synthetic_root, tmp_path):
    cfg = Config.fromfile(str(REPO / "configs" / "centerpoint" / "centerpoint-tiny_synthetic.py"))
    for split in ("train_dataloader", "val_dataloader", "test_dataloader"):
        cfg.merge_from_dict({f"{split}.dataset.data_root": str(synthetic_root), f"{split}.num_workers": 0})
    cfg.merge_from_dict({"work_dir": str(tmp_path / "work")}, allow_new_keys=True)
    cfg.merge_from_dict({"model.heads.object.test_cfg.pre_max_size": 100,
                         "model.heads.object.test_cfg.score_threshold": 0.0})
    torch.manual_seed(0)
    model = build_model(cfg)
    ckpt = tmp_path / "ckpt.pth"
    atomic_torch_save({"state_dict": model.state_dict()}, ckpt)
    out, show, mc = tmp_path / "results.json", tmp_path / "show", tmp_path / "preds.mcap"
    metrics = Runner(cfg).test(ckpt, out=out, show_dir=show, out_mcap=mc, show_score_thr=0.0)
    assert {"mAP", "NDS", "car_AP"} <= set(metrics)
    res = json.loads(out.read_text())
    assert res["metrics"] == metrics and len(res["predictions"]) == 2
    assert all("nusc_boxes" not in p for p in res["predictions"])  # the model's boxes stay in the lidar frame
    sub = json.loads((tmp_path / "results_nusc.json").read_text())
    assert set(sub) == {"meta", "results"} and len(sub["results"]) == 2
    first = next(iter(sub["results"].values()))[0]
    assert set(first) == {"sample_token", "translation", "size", "rotation", "velocity", "detection_name",
                          "detection_score", "attribute_name"}
    # the written submission scores to the same numbers through the metric on the dataset's GT
    ds = build_dataset(cfg, "test")
    gt = {"samples": {}, "results": {}}
    for i in range(len(ds)):
        g = ds.get_nusc_gt(i)
        gt["samples"][g["sample_token"]] = {"ego_translation": g["ego_translation"]}
        gt["results"][g["sample_token"]] = g["gt_nusc_boxes"]
    again = evaluate_nuscenes(gt, sub, cfg.val_evaluator["config"])
    assert again["NDS"] == metrics["NDS"]
    # --out-mcap: the predictions as boxes beside the sensor topics and the ground truth, one message per sample
    from mcap.reader import make_reader

    with open(mc, "rb") as f:
        msgs = {}
        for _, channel, msg in make_reader(f).iter_messages():
            msgs.setdefault(channel.topic, []).append(msg)
    assert {"/LIDAR_TOP/points", "/gt/boxes/scene", "/pred/boxes/scene", "/pred/boxes/markers"} <= set(msgs)
    assert len(msgs["/pred/boxes/scene"]) == 2
    first_pred = json.loads(msgs["/pred/boxes/scene"][0].data)["entities"]
    token = msgs["/pred/boxes/scene"][0].log_time == msgs["/LIDAR_TOP/points"][0].log_time
    assert token and len(first_pred) == len(res["predictions"][0]["boxes_3d"])  # threshold 0: every box
    pngs = sorted(show.glob("*.png"))
    assert len(pngs) == 2 and all(p.stat().st_size > 10_000 for p in pngs)
    _keep(pngs[0])


def _keep(path: Path, where: str = "/tmp/nsmae_show") -> None:
    """Copy a drawn image somewhere a person can open it after the run (NSMAE_KEEP_PNG=1)."""
    import os
    import shutil

    if os.environ.get("NSMAE_KEEP_PNG"):
        Path(where).mkdir(parents=True, exist_ok=True)
        shutil.copy(path, Path(where) / path.name)
