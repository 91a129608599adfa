"""Robot kinematics with MJX: config, hand-computed forward kinematics, IK round trip, feasibility reasons,
motion checks and speed limits."""

from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest

pytest.importorskip("mujoco")
pytest.importorskip("mujoco.mjx")

from peeropt._geometry.cameras import Pose, rotation_xyz  # noqa: E402
from peeropt._geometry.motions import horizontal_shift, motion_by_name  # noqa: E402
from peeropt._robot.model import (  # noqa: E402
    REASON_BALANCE,
    REASON_FOOT,
    REASON_JOINT,
    load_robot,
    load_robot_config,
    rotation_to_quaternion,
)

ROOT = Path(__file__).resolve().parents[1]
ANYMAL = ROOT / "configs/robots/anymal_like.toml"
SMALL = ROOT / "configs/robots/small_quadruped.toml"
FK_ATOL = 2e-5  # m: float32 kinematics of a ~1 m chain
IK_ATOL = 1e-4  # m: converged IK leaves ~1e-7 m; the feasibility tolerance is 1e-3 m


@pytest.fixture(scope="module")
def robot():
    return load_robot(ANYMAL)  # cached per path: one compilation shared with tests/test_reach.py


def _rx(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _ry(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def hand_feet(q, R_world_base, p_world_base):
    """Feet of the anymal_like model from its published dimensions (see the MJCF header)."""
    feet = []
    for leg, (sx, sy) in enumerate([(1, 1), (1, -1), (-1, 1), (-1, -1)]):
        haa, hfe, kfe = q[3 * leg : 3 * leg + 3]
        hip = np.array([0.30 * sx, 0.10 * sy, 0.0])
        thigh = np.array([0.06 * sx, 0.07 * sy, -0.04])
        # HAA axis is +x on left legs and -x on right legs (positive = abduction on every leg).
        p = hip + _rx(sy * haa) @ (thigh + _ry(hfe) @ (np.array([0, 0, -0.285]) + _ry(kfe) @ [0, 0, -0.32]))
        feet.append(R_world_base @ p + p_world_base)
    return np.array(feet)


def test_config_is_frozen_and_complete():
    cfg = load_robot_config(ANYMAL)
    assert cfg.name == "anymal_like" and cfg.model.exists()
    assert len(cfg.stance.feet) == len(cfg.stance.footholds) == 4
    with pytest.raises(Exception):
        cfg.name = "other"  # frozen dataclass


def test_bad_config_names_the_file(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "x"\nmodel = "anymal_like.xml"\n')  # no [stance]
    with pytest.raises(ValueError, match="bad.toml"):
        load_robot_config(bad)


def test_model_dimensions_and_mass(robot):
    assert robot.total_mass == pytest.approx(45.0, abs=0.01)
    assert robot.joint_names == tuple(
        f"{leg}_{j}" for leg in ("LF", "RF", "LH", "RH") for j in ("HAA", "HFE", "KFE")
    )
    # HAA limits are the public ANYmal C ranges (0.49 rad abduction, 0.72 rad adduction).
    np.testing.assert_allclose(robot.joint_lower[::3], -0.72)
    np.testing.assert_allclose(robot.joint_upper[::3], 0.49)


@pytest.mark.parametrize("case", ["zero", "standing", "asymmetric_tilted"])
def test_forward_kinematics_matches_hand_computation(robot, case):
    rng = np.random.default_rng(3)
    q = {
        "zero": np.zeros(12),
        "standing": np.asarray(robot.q_standing),
        "asymmetric_tilted": rng.uniform(-0.6, 0.6, 12),
    }[case]
    R = np.eye(3) if case != "asymmetric_tilted" else np.asarray(rotation_xyz(0.1, -0.2, 0.3))
    p = np.array([0.0, 0.0, 0.52]) if case != "asymmetric_tilted" else np.array([0.1, -0.05, 0.6])
    T_world_base = Pose(jnp.asarray(R[None], jnp.float32), jnp.asarray(p[None], jnp.float32))
    feet, T_world_camera, com = robot.forward_kinematics(q[None], T_world_base)
    np.testing.assert_allclose(np.asarray(feet[0]), hand_feet(q, R, p), atol=FK_ATOL)
    # Camera on the front of the base, 0.42 m ahead and 0.05 m up, OpenCV axes: z forward = base x.
    np.testing.assert_allclose(
        np.asarray(T_world_camera.translation[0]), R @ [0.42, 0, 0.05] + p, atol=FK_ATOL
    )
    np.testing.assert_allclose(
        np.asarray(T_world_camera.rotation[0]), R @ np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]]), atol=1e-6
    )
    if case == "zero":
        # Straight legs: feet 0.645 m below the base at (+-0.36, +-0.17).
        np.testing.assert_allclose(
            np.asarray(feet[0]),
            [[0.36, 0.17, -0.125], [0.36, -0.17, -0.125], [-0.36, 0.17, -0.125], [-0.36, -0.17, -0.125]],
            atol=FK_ATOL,
        )


def test_standing_pose_is_on_the_footholds(robot):
    s = robot.standing
    assert bool(s.feasible)
    np.testing.assert_allclose(np.asarray(s.foot_error), 0.0, atol=IK_ATOL)
    # Symmetric stance: symmetric joints, centre of mass under the base centre.
    q = np.asarray(robot.q_standing).reshape(4, 3)
    np.testing.assert_allclose(q[0], q[1], atol=1e-5)
    np.testing.assert_allclose(q[0] * [1, -1, -1], q[2], atol=1e-5)
    np.testing.assert_allclose(np.asarray(s.com)[:2], 0.0, atol=1e-4)


def test_ik_round_trip(robot):
    rng = np.random.default_rng(0)
    off = rng.uniform([-0.06, -0.06, -0.05, -0.08, -0.08, -0.1], [0.06, 0.06, 0.03, 0.08, 0.08, 0.1], (40, 6))
    T_world_base = robot.base_poses(off)
    res = robot.solve_ik(T_world_base)
    assert bool(np.all(res.feasible)), robot.reasons(res)
    feet, T_world_camera, _ = robot.forward_kinematics(res.joints, T_world_base)
    np.testing.assert_allclose(np.asarray(feet), np.broadcast_to(robot.footholds, feet.shape), atol=IK_ATOL)
    assert np.all(np.asarray(res.joints) >= robot.joint_lower - 1e-6)
    assert np.all(np.asarray(res.joints) <= robot.joint_upper + 1e-6)
    np.testing.assert_allclose(
        np.asarray(T_world_camera.translation), np.asarray(res.T_world_camera.translation), atol=FK_ATOL
    )
    # Batched and one-by-one solutions agree (the batch is padded to one compiled size).
    one = robot.solve_ik(T_world_base[3:4])
    np.testing.assert_allclose(np.asarray(one.joints[0]), np.asarray(res.joints[3]), atol=1e-5)


def test_far_request_reports_feet_and_joints(robot):
    off = np.zeros((1, 6))
    off[0, 2] = 0.30  # 30 cm up: the legs cannot reach the ground
    res = robot.solve_ik(robot.base_poses(off))
    assert not bool(res.feasible[0])
    assert int(res.reasons[0]) & REASON_FOOT
    why = robot.reasons(res)[0]
    assert all(any(w.startswith(f"foot {f} ") for w in why) for f in robot.foot_names)
    assert float(res.foot_error[0].min()) > 0.1  # about 0.2 m short, not clipped to the foothold


def test_joint_limit_reason_names_the_joint(robot):
    off = np.zeros((1, 6))
    off[0, 2] = -0.2  # 20 cm down: knees bend past their limit while the feet stay put
    res = robot.solve_ik(robot.base_poses(off))
    assert int(res.reasons[0]) == REASON_JOINT
    why = " ".join(robot.reasons(res)[0])
    assert "joint LF_KFE" in why and "outside" in why


def test_balance_reason(robot):
    # Lean the base sideways far enough that the CoM leaves the 12 cm margin while the legs still reach.
    off = np.zeros((12, 6))
    off[:, 1] = np.linspace(0.10, 0.21, 12)
    res = robot.solve_ik(robot.base_poses(off))
    flags = np.asarray(res.reasons)
    assert flags[0] == 0
    balance_only = np.flatnonzero(flags == REASON_BALANCE)
    assert balance_only.size > 0, flags
    assert "balance" in robot.reasons(res)[balance_only[0]][0]
    assert float(res.com_margin[balance_only[0]]) < robot.config.limits.com_margin


def test_quaternion_matches_mujoco():
    import mujoco

    rng = np.random.default_rng(1)
    for _ in range(20):
        R = np.asarray(rotation_xyz(*rng.uniform(-np.pi, np.pi, 3)), np.float64)
        q = np.asarray(rotation_to_quaternion(jnp.asarray(R)), np.float64)
        back = np.zeros(9)
        mujoco.mju_quat2Mat(back, q / np.linalg.norm(q))
        np.testing.assert_allclose(back.reshape(3, 3), R, atol=1e-5)


def test_check_motion_reports_unreachable_samples(robot):
    plan = robot.check_motion(horizontal_shift(0.8, 9))  # far wider than the reach
    assert plan.joints.shape == (9, 12)
    assert plan.feasible[4] and not plan.feasible[0] and not plan.feasible[-1]
    assert plan.reasons[0] and not plan.reasons[4]
    # Not clipped: the end sample's base is where the motion asked for it, 0.4 m to the side.
    dy = float(plan.ik.T_world_base.translation[0, 1] - robot.T_world_base_nominal.translation[1])
    assert dy == pytest.approx(0.4, abs=1e-5)  # camera -x is base +y


def test_motion_speeds_and_min_duration(robot):
    lim = robot.config.limits
    plan = robot.check_motion(horizontal_shift(0.2, 31, duration=1.0))
    assert plan.all_feasible
    assert plan.max_linear_speed == pytest.approx(0.2, rel=1e-3)
    assert plan.max_angular_speed == pytest.approx(0.0, abs=1e-4)
    # Uniform timing: 0.2 m/s against 0.3 m/s -> 2/3 s; rest to rest with 1 m/s^2: 0.2/0.3 + 0.3 s.
    assert plan.min_duration == pytest.approx(0.2 / lim.max_linear_speed, rel=1e-3)
    assert plan.min_duration_rest_to_rest == pytest.approx(0.2 / 0.3 + 0.3, rel=1e-3)
    assert plan.within_limits
    assert not robot.check_motion(horizontal_shift(0.2, 31, duration=0.3)).within_limits
    rot = robot.check_motion(motion_by_name("rotation", 0.15, 15, pivot_distance=0.4, duration=1.0))
    assert rot.all_feasible and rot.max_angular_speed > 0.3


@pytest.mark.slow
def test_another_robot_is_just_a_config():
    small = load_robot(SMALL)
    assert small.n_joints == 12 and bool(small.standing.feasible)
    # The mount tilts the camera 10 degrees down: its optical axis points below the horizon.
    z_axis = np.asarray(small.T_world_camera_nominal.rotation)[:, 2]
    assert z_axis[2] == pytest.approx(-np.sin(np.radians(10)), abs=1e-5)
    plan = small.check_motion(horizontal_shift(0.05, 5))
    assert plan.all_feasible and not small.check_motion(horizontal_shift(0.8, 5)).all_feasible


def test_robot_parts_are_built_alone(robot):
    from peeropt._robot import model as rm

    # Joints moving disjoint sets of feet share a colour; every joint gets one, the mask marks the feet it moves.
    moves = {10: [0], 11: [0], 12: [1], 13: [0, 1]}
    colours, colour_of, mask = rm._jacobian_colouring(np.array([10, 11, 12, 13]), moves, 2)
    assert colours.sum(0).tolist() == [1, 1, 1, 1] and colour_of[0] == colour_of[2] != colour_of[1]
    assert mask.shape == (6, 4) and mask[:3].tolist() == [[True, True, False, True]] * 3
    stance = robot.config.stance
    with pytest.raises(ValueError, match="unknown joints"):
        rm._joint_guess(rm.StanceConfig(stance.base_position, stance.base_rpy_deg, stance.feet, stance.footholds,
                                        {"no_such_joint": 0.0}), robot.joint_names, robot.joint_lower,
                        robot.joint_upper)
    ids = rm._model_indices(robot.mj_model, robot.config)
    assert ids.camera_id == robot.camera_id and ids.foot_ids.tolist() == robot.foot_ids.tolist()
    tables = rm._joint_tables(robot.mj_model, robot.config, ids.foot_ids)
    assert tables.names == robot.joint_names and len(tables.ids) == robot.n_joints
    np.testing.assert_array_equal(tables.lower, robot.joint_lower)
