"""evaluate(): result keys and JSON form, plot_errors() output, the io.export re-export."""
import json

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from r2live_ti.eval import Trajectory, evaluate, evaluate_files, plot_errors, to_json_dict, write_tum


def _pair(n=600, seed=50):
    rng = np.random.default_rng(seed)
    t = np.arange(n) * 0.05
    p = np.stack([np.cos(t / 5) * 10, np.sin(t / 5) * 10, 0.2 * np.sin(t)], 1)
    R = Rotation.from_rotvec(np.stack([0 * t, 0 * t, t / 5], 1)).as_matrix()
    gt = Trajectory.from_rotations(t, p, R)
    est = Trajectory.from_rotations(t + rng.uniform(-0.002, 0.002, n), p + rng.normal(0, 0.05, (n, 3)), R)
    return est, gt


def test_evaluate_result_has_the_documented_keys_and_sane_values():
    est, gt = _pair()
    r = evaluate(est, gt, align="se3")
    for k in ("ate_rmse_m", "ate_mean_m", "ate_median_m", "ate_max_m", "rpe", "matched", "align"):
        assert k in r
    assert r["matched"] == 600 and r["align"] == "se3"
    # noise 0.05 m per axis -> |e| rmse ~ 0.05 * sqrt(3)
    assert r["ate_rmse_m"] == pytest.approx(0.05 * np.sqrt(3), rel=0.1)
    assert r["ate_median_m"] <= r["ate_rmse_m"] <= r["ate_max_m"]
    assert r["rpe"]["deltas"][0]["trans_m"]["n"] > 500
    json.dumps(to_json_dict(r))                                # serialisable
    assert "series" not in to_json_dict(r)
    for a in ("sim3", "posyaw", "none"):
        assert evaluate(est, gt, align=a)["ate_rmse_m"] < 0.2
    with pytest.raises(ValueError, match="alignment"):
        evaluate(est, gt, align="bogus")


def test_evaluate_reports_when_nothing_associates():
    est, gt = _pair()
    far = Trajectory(est.stamps_s + 1000.0, est.p, est.quat_xyzw)
    with pytest.raises(ValueError, match="same clock"):
        evaluate(far, gt)


def test_evaluate_files_and_plot(tmp_path):
    est, gt = _pair()
    write_tum(est, tmp_path / "est.tum")
    write_tum(gt, tmp_path / "gt.tum")
    r = evaluate_files(tmp_path / "est.tum", tmp_path / "gt.tum", align="posyaw")
    assert r["matched"] == 600
    out = plot_errors(r, tmp_path / "plots" / "errors.png")
    img = cv2.imread(str(out))
    assert img is not None and img.shape[0] >= 300 and img.shape[1] >= 600
    assert img.std() > 5                                      # something was drawn


def test_export_module_reexports_writers(tmp_path):
    from r2live_ti.io.export.trajectory import write_euroc_csv, write_kitti
    from r2live_ti.io.export import trajectory as export_traj
    est, _ = _pair(10)
    write_kitti(est, tmp_path / "k.txt")
    write_euroc_csv(est, tmp_path / "e.csv")
    assert len((tmp_path / "k.txt").read_text().splitlines()) == 10
    assert export_traj.write_tum is write_tum


def test_kitti_files_without_times_are_matched_by_index(tmp_path):
    from r2live_ti.eval import write_kitti
    est, gt = _pair(200)
    write_kitti(est, tmp_path / "est.txt")
    write_kitti(gt, tmp_path / "gt.txt")
    r = evaluate_files(tmp_path / "est.txt", tmp_path / "gt.txt", align="se3")
    assert r["matched"] == 200
    direct = evaluate(Trajectory(gt.stamps_s, est.p, est.quat_xyzw), gt, align="se3")
    assert r["ate_rmse_m"] == pytest.approx(direct["ate_rmse_m"], rel=1e-9)
    write_kitti(gt.subset(np.arange(150)), tmp_path / "short.txt")
    with pytest.raises(ValueError, match="index"):
        evaluate_files(tmp_path / "est.txt", tmp_path / "short.txt")
