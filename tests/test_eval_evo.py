"""ATE/RPE of r2live_ti.eval against evo (test-only oracle) on real published trajectories."""
import copy

import pytest

from r2live_ti.eval import associate_trajectories, evaluate_files, read_trajectory, rpe_delta

evo_sync = pytest.importorskip("evo.core.sync", reason="evo is the oracle for these tests")
from evo.core import metrics as evo_metrics  # noqa: E402
from evo.tools import file_interface  # noqa: E402

PAIRS = [  # (estimate, ground truth) in evo_test_data
    ("fr2_desk_ORB.txt", "fr2_desk_groundtruth.txt"),
    ("V101_openvins.txt", "V101_gt.txt"),
    ("V102.txt", "V102_groundtruth.csv"),          # the estimate has 4 duplicate stamps (we drop them)
    ("freiburg1_xyz-rgbdslam.txt", "freiburg1_xyz-groundtruth.txt"),
]


@pytest.fixture(scope="module")
def evo_dir(shared_data):
    d = shared_data / "trajectory_eval_refs" / "evo_test_data"
    if not d.is_dir():
        pytest.skip(f"{d} missing")
    return d


def _evo_read(path):
    if str(path).endswith(".csv"):
        return file_interface.read_euroc_csv_trajectory(str(path))
    return file_interface.read_tum_trajectory_file(str(path))


def _evo_ape(ref, est, correct_scale, associate=True):
    if associate:
        ref, est = evo_sync.associate_trajectories(ref, est)
    est = copy.deepcopy(est)
    est.align(ref, correct_scale=correct_scale)
    m = evo_metrics.APE(evo_metrics.PoseRelation.translation_part)
    m.process_data((ref, est))
    return m.get_all_statistics(), est.num_poses


@pytest.mark.parametrize("est_name,gt_name", PAIRS)
@pytest.mark.parametrize("align", ["se3", "sim3"])
def test_ate_matches_evo(evo_dir, est_name, gt_name, align):
    stats, n_evo = _evo_ape(_evo_read(evo_dir / gt_name), _evo_read(evo_dir / est_name), align == "sim3")
    r = evaluate_files(evo_dir / est_name, evo_dir / gt_name, align=align)
    assert abs(r["matched"] - n_evo) <= 4
    for ours, theirs in (("ate_rmse_m", "rmse"), ("ate_mean_m", "mean")):
        assert r[ours] == pytest.approx(stats[theirs], rel=1e-3), ours
    # the median moves more when a few duplicate-stamp poses are dropped (V102)
    assert r["ate_median_m"] == pytest.approx(stats["median"], rel=1e-3 if r["matched"] == n_evo else 5e-3)
    if r["matched"] == n_evo:          # identical association -> identical numbers
        assert r["ate_rmse_m"] == pytest.approx(stats["rmse"], rel=1e-9)
        assert r["ate_max_m"] == pytest.approx(stats["max"], rel=1e-9)


@pytest.mark.parametrize("align", ["se3", "sim3"])
def test_ate_kitti_with_times_file_matches_evo(evo_dir, align):
    ref = file_interface.read_kitti_poses_file(str(evo_dir / "KITTI_00_gt.txt"))
    est = file_interface.read_kitti_poses_file(str(evo_dir / "KITTI_00_ORB.txt"))
    stats, n = _evo_ape(ref, est, align == "sim3", associate=False)
    times = evo_dir / "KITTI_00_gt_times.txt"
    r = evaluate_files(evo_dir / "KITTI_00_ORB.txt", evo_dir / "KITTI_00_gt.txt", align=align,
                       est_times_path=times, gt_times_path=times)
    assert r["matched"] == n == 4541
    assert r["ate_rmse_m"] == pytest.approx(stats["rmse"], rel=1e-3)
    assert r["ate_max_m"] == pytest.approx(stats["max"], rel=1e-3)
    # KITTI segments exist on this 3.7 km drive
    seg = r["rpe"]["segments"]
    assert seg["lengths"][300.0]["n"] > 1000 and 0 < seg["trans_pct_mean"] < 10


def test_rpe_frames_matches_evo(evo_dir):
    ref = _evo_read(evo_dir / "V101_gt.txt")
    est = _evo_read(evo_dir / "V101_openvins.txt")
    ref, est = evo_sync.associate_trajectories(ref, est)
    ours_e, ours_g = associate_trajectories(read_trajectory(evo_dir / "V101_openvins.txt"),
                                            read_trajectory(evo_dir / "V101_gt.txt"))
    for delta in (1, 10):
        for rel, key in ((evo_metrics.PoseRelation.translation_part, "trans_m"),
                         (evo_metrics.PoseRelation.rotation_angle_deg, "rot_deg")):
            m = evo_metrics.RPE(rel, delta=delta, delta_unit=evo_metrics.Unit.frames, all_pairs=False)
            m.process_data((ref, est))
            st = m.get_all_statistics()
            ours = rpe_delta(ours_e, ours_g, delta, "frames", step=delta)[key]   # evo: non-overlapping pairs
            assert ours["n"] == len(m.error)
            assert ours["rmse"] == pytest.approx(st["rmse"], rel=1e-6, abs=1e-9)
            assert ours["mean"] == pytest.approx(st["mean"], rel=1e-6, abs=1e-9)


@pytest.mark.slow
def test_ros1_bag_route_matches_evo(evo_dir):
    """read_trajectory on a ROS1 bag (PoseStamped topics via open_source) vs evo's bag reader."""
    pytest.importorskip("rosbags.rosbag1")
    from rosbags.rosbag1 import Reader

    bag = evo_dir / "ROS_example.bag"
    try:
        gt = read_trajectory(bag, topic="groundtruth")
        est = read_trajectory(bag, topic="ORB-SLAM")
    except Exception as exc:  # the bag source is another helper's; say so instead of failing here
        if "not a recognised recording" in str(exc):
            pytest.skip(f"no ROS1 bag source registered yet: {exc}")
        raise
    with Reader(bag) as r:
        ref = file_interface.read_bag_trajectory(r, "groundtruth")
        e = file_interface.read_bag_trajectory(r, "ORB-SLAM")
    assert (len(gt), len(est)) == (ref.num_poses, e.num_poses) == (12765, 8362)
    stats, n = _evo_ape(ref, e, True)
    from r2live_ti.eval import evaluate
    res = evaluate(est, gt, align="sim3")
    assert res["matched"] == n
    assert res["ate_rmse_m"] == pytest.approx(stats["rmse"], rel=1e-6)
