"""``d2hc eval`` end to end on PLY files with a known offset."""

from __future__ import annotations

import json

import numpy as np
import pytest

from pipeline.cli import main
from pipeline.io.ply import PlyCloud, write_ply


def plane(n: int = 51, spacing: float = 0.02) -> np.ndarray:
    xs = np.arange(n) * spacing
    gx, gy = np.meshgrid(xs, xs)
    return np.stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)], axis=1)


@pytest.fixture
def clouds(tmp_path):
    gt = plane()
    pred_path, gt_path = tmp_path / "pred.ply", tmp_path / "gt.ply"
    write_ply(pred_path, PlyCloud(gt + [0.0, 0.0, 0.05]))
    write_ply(gt_path, PlyCloud(gt))
    return pred_path, gt_path


def test_eval_prints_metrics_and_writes_a_plot(clouds, tmp_path, capsys):
    pred, gt = clouds
    png = tmp_path / "pr.png"
    assert main(["eval", str(pred), str(gt), "--tau", "0.04", "0.07", "--plot", str(png)]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["tau_source"] == "given"
    assert [t["tau"] for t in out["per_tau"]] == [0.04, 0.07]
    assert [t["f_score"] for t in out["per_tau"]] == [0.0, 1.0]
    assert out["accuracy_mean"] == pytest.approx(0.05)
    assert out["num_pred"] == out["num_gt"] == 51 * 51
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_eval_default_taus_follow_the_ground_truth_spacing(clouds, capsys):
    pred, gt = clouds
    assert main(["eval", str(pred), str(gt)]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["tau_source"] == "gt_median_spacing" and out["plot"] is None
    assert [t["tau"] for t in out["per_tau"]] == pytest.approx([0.02, 0.04, 0.08])
    assert [t["precision"] for t in out["per_tau"]] == [0.0, 0.0, 1.0]


def test_eval_missing_file_is_a_clear_error(clouds, tmp_path, capsys):
    pred, _ = clouds
    assert main(["eval", str(pred), str(tmp_path / "nope.ply")]) == 2
    assert "nope.ply" in capsys.readouterr().err
