"""The refinement's pose stage: the body fitted to 2D (and world) landmarks, torch-free.

Scenes are made here: a random body (Anny, shipped) in a random pose seen by a camera; its
landmarks are the ground truth's joints, projected, with noise and dropout. The "network"
answer is the same body with some joints turned away; the fit must bring it back."""
import numpy as np
import pytest

from hoitg.core.common.body import SHIPPED, BodyLBS
from hoitg.core.common.geometry import axis_angle_to_matrix
from hoitg.core.common.joints import BLAZEPOSE_NAMES, JOINT_NAMES, landmark_joint_pairs
from hoitg.core.fit.pose import BONES, deform, fit_pose, pa_mpjpe

F, C = np.array([900.0, 900.0]), np.array([320.0, 240.0])
PERTURBED = ["left_hip", "right_hip", "left_knee", "right_knee", "left_shoulder", "right_shoulder", "left_elbow",
             "right_elbow", "spine1", "spine2"]


@pytest.fixture(scope="module")
def body():
    return BodyLBS.from_npz(SHIPPED["anny"], "anny")


def to6d(rot):
    return rot[..., :, :2].reshape(*rot.shape[:-2], 6)


def scene(body, rng, perturb: bool):
    betas = rng.normal(size=10) * 0.5
    w = rng.normal(size=(52, 3)) * 0.25
    w[0] = [np.pi, 0, 0]  # upright in the camera frame (y down)
    w[0] += rng.normal(size=3) * 0.2
    rot_gt = axis_angle_to_matrix(w)
    pelvis = np.array([rng.uniform(-0.3, 0.3), rng.uniform(-0.2, 0.2), rng.uniform(3.0, 4.5)])
    v, j = body.forward(betas, rot_gt)
    j_gt = j + pelvis
    rot_net = rot_gt.copy()
    if perturb:
        for name in PERTURBED:
            k = JOINT_NAMES.index(name)
            rot_net[k] = axis_angle_to_matrix(rng.normal(size=3) * 0.35) @ rot_net[k]
    v, j = body.forward(betas, rot_net)
    uv = j_gt[:, :2] / j_gt[:, 2:3] * F + C
    lms = [(jj, *(uv[jj] + rng.normal(size=2) * 2.0), 0.9) for _, jj in landmark_joint_pairs(BLAZEPOSE_NAMES)
           if rng.random() >= 0.2]
    bones = []
    for a, b in BONES:
        ia, ib = JOINT_NAMES.index(a), JOINT_NAMES.index(b)
        d = (j_gt[ib] - j_gt[ia]) + rng.normal(size=3) * 0.02
        bones.append((ia, ib, d / np.linalg.norm(d), 0.9))
    return betas, rot_net, v + pelvis, j + pelvis, j_gt, lms, bones


def test_numpy_skinning_equals_the_torch_body_model(body):
    torch = pytest.importorskip("torch")
    from hoitg.model.body import load_body_model
    from hoitg.model.body.lbs import body_arrays_sha256

    m = load_body_model("anny")
    rng = np.random.default_rng(1)
    betas, p6 = rng.normal(size=10), rng.normal(size=(52, 6))
    out = m(torch.tensor(betas[None], dtype=torch.float32), torch.tensor(p6[None], dtype=torch.float32))
    from hoitg.core.common.geometry import rot6d_to_matrix

    v, j = body.forward(betas, rot6d_to_matrix(p6))
    assert np.abs(v - out["vertices"][0].numpy()).max() < 1e-5
    assert np.abs(j - out["joints"][0].numpy()).max() < 1e-5
    assert body.arrays_sha256() == body_arrays_sha256(m)


def test_a_perturbed_pose_is_brought_back_and_a_right_one_is_left_alone(body):
    rng = np.random.default_rng(7)
    before, after, times = [], [], []
    import time

    for _ in range(8):
        betas, rot_net, v, j, j_gt, lms, bones = scene(body, rng, perturb=True)
        t = time.perf_counter()
        fit = fit_pose(body, betas, to6d(rot_net), v, j, lms, F, C, bones)
        times.append(time.perf_counter() - t)
        assert fit.accepted, fit.reason
        assert fit.error_fit_px < 0.5 * fit.error_network_px
        before.append(pa_mpjpe(j[:22], j_gt[:22]))
        after.append(pa_mpjpe(fit.joints[:22], j_gt[:22]))
    # the bar: at least 20% better PA-MPJPE where the network's pose is off
    assert np.mean(after) <= 0.8 * np.mean(before), (np.mean(before), np.mean(after))
    assert np.median(times) < 0.5  # generous: the benchmark (docs) records the real figure
    for _ in range(6):
        betas, rot_net, v, j, j_gt, lms, bones = scene(body, rng, perturb=False)
        fit = fit_pose(body, betas, to6d(rot_net), v, j, lms, F, C, bones)
        assert not fit.accepted and "agrees" in fit.reason  # unchanged: the network's mesh is returned


def test_the_deformation_keeps_the_networks_detail(body):
    """No change leaves the mesh exactly; a change moves a vertex with its bones only: the network's
    own offsets from the posed template (its detail) ride along unchanged in each bone's frame."""
    rng = np.random.default_rng(3)
    betas, rot_net, v, j, _, _, _ = scene(body, rng, perturb=False)
    detail = rng.normal(size=v.shape) * 0.01
    x0 = np.zeros(16 * 3 + 3)
    v2, j2 = deform(body, betas, rot_net, x0, v + detail, j)
    assert np.abs(v2 - (v + detail)).max() < 1e-9 and np.abs(j2 - j).max() < 1e-9
    # a pure shift moves everything by it
    x = x0.copy()
    x[-3:] = [0.1, -0.05, 0.2]
    v3, _ = deform(body, betas, rot_net, x, v + detail, j)
    assert np.allclose(v3 - (v + detail), [0.1, -0.05, 0.2], atol=1e-9)
    # turning the left elbow moves the left hand, not the right one nor the head
    x = x0.copy()
    k = 16 * 0  # index of left_elbow among FIT_JOINTS
    from hoitg.core.fit.pose import FIT_JOINTS

    k = FIT_JOINTS.index(JOINT_NAMES.index("left_elbow"))
    x[3 * k:3 * k + 3] = [0.0, 0.0, 0.8]
    v4, j4 = deform(body, betas, rot_net, x, v + detail, j)
    moved = np.linalg.norm(j4 - j, axis=1)
    assert moved[JOINT_NAMES.index("left_wrist")] > 0.05
    assert moved[JOINT_NAMES.index("right_wrist")] < 1e-9 and moved[JOINT_NAMES.index("nose")] < 1e-9
    # the finger-tip keypoints go with their hand (not with the pelvis)
    assert moved[JOINT_NAMES.index("left_index_tip")] > 0.05 and moved[JOINT_NAMES.index("right_index_tip")] < 1e-9
    # the offsets of the hand's vertices, seen from the wrist's frame, are what they were
    w = body.lbs_weights[:, JOINT_NAMES.index("left_wrist")] > 0.99
    assert w.sum() > 20
    d_before = (v + detail)[w] - j[JOINT_NAMES.index("left_wrist")]
    d_after = v4[w] - j4[JOINT_NAMES.index("left_wrist")]
    assert np.allclose(np.linalg.norm(d_before, axis=1), np.linalg.norm(d_after, axis=1), atol=1e-6)


def test_too_few_landmarks_are_no_fit(body):
    rng = np.random.default_rng(0)
    betas, rot_net, v, j, _, lms, _ = scene(body, rng, perturb=True)
    fit = fit_pose(body, betas, to6d(rot_net), v, j, lms[:4], F, C)
    assert not fit.accepted and "too few landmarks" in fit.reason


def test_a_shape_off_from_the_persons_is_refitted(body):
    """The network's shape differs from the person's (the first coefficients, height and build, off
    by 1.2): with the joints, the shape is refitted, the landmarks agree better than with the pose
    alone, and the fitted coefficients move toward the person's. The deformation with a shape change
    is exact where a vertex follows one bone: it equals the body posed with the fitted pose and shape."""
    import hoitg.core.fit.pose as P

    rng = np.random.default_rng(11)
    gains, toward = [], []
    for _ in range(5):
        betas, rot_net, v, j, j_gt, lms, bones = scene(body, rng, perturb=True)
        off = np.zeros(10)
        off[:3] = rng.choice([-1.2, 1.2], 3)
        b_net = betas + off  # the network's shape, posed with its pose
        v_n, j_n = body.forward(b_net, rot_net)
        pelvis = j[0]
        v_n, j_n = v_n + pelvis, j_n + pelvis
        ratio = P.SHAPE_GATE_RATIO
        try:
            P.SHAPE_GATE_RATIO = -1.0  # pose only
            pose_only = fit_pose(body, b_net, to6d(rot_net), v_n, j_n, lms, F, C, bones)
        finally:
            P.SHAPE_GATE_RATIO = ratio
        fit = fit_pose(body, b_net, to6d(rot_net), v_n, j_n, lms, F, C, bones)
        assert fit.accepted and pose_only.accepted
        gains.append(fit.error_fit_px / pose_only.error_fit_px)
        toward.append(fit.shape_change > 0)
    assert np.mean(gains) < 0.8 and sum(toward) >= 4, (gains, toward)


def test_the_shape_deformation_is_exact_where_a_vertex_follows_one_bone(body):
    rng = np.random.default_rng(5)
    betas, rot_net, v, j, _, _, _ = scene(body, rng, perturb=False)
    from hoitg.core.fit.pose import FIT_JOINTS

    x = np.zeros(16 * 3 + 3 + 10)
    x[3 * FIT_JOINTS.index(JOINT_NAMES.index("left_elbow")) + 2] = 0.6
    x[-10:] = rng.normal(size=10) * 0.8
    v2, j2 = deform(body, betas, rot_net, x, v, j)
    rot = rot_net.copy()
    k = JOINT_NAMES.index("left_elbow")
    rot[k] = axis_angle_to_matrix(np.array([0.0, 0.0, 0.6])) @ rot_net[k]
    v_ref, j_ref = body.forward(betas + x[-10:], rot)
    rigid = body.lbs_weights.max(1) > 0.9999
    assert rigid.sum() > 100
    assert np.abs(v2[rigid] - (v_ref + j[0])[rigid]).max() < 1e-6
    assert np.abs(j2[:22] - (j_ref + j[0])[:22]).max() < 1e-6  # the skeleton too


def test_landmarks_with_left_and_right_exchanged_are_put_back_on_their_sides(body):
    """A person model that takes a back view for a front view labels the left wrist 'right_wrist': the
    landmarks keep their places and take their sides from the network's joints; correct labels stay."""
    from hoitg.core.fit.pose import MIRROR, resolve_left_right

    rng = np.random.default_rng(3)
    betas, rot_net, v, j, j_gt, lms, bones = scene(body, rng, perturb=False)
    same, swapped = resolve_left_right(lms, j, F, C)
    assert not swapped and same == lms
    flipped = [(int(MIRROR[jj]), x, y, w) for jj, x, y, w in lms]
    assert sum(MIRROR[jj] != jj for jj, *_ in lms) >= 8  # the test means something: most landmarks have a side
    back, swapped = resolve_left_right(flipped, j, F, C)
    assert swapped and back == lms
    # and the fit to the put-back landmarks leaves the right pose alone (no twist through the body)
    fit = fit_pose(body, betas, to6d(rot_net), v, j, back, F, C, bones)
    assert not fit.accepted


def test_one_pair_of_limbs_with_its_sides_exchanged_is_put_back(body):
    """A person model that labels the rest of the body right but the legs the other way round (a child kicking
    a ball seen from the side): the legs' labels are put back and said so; the arms and correct labels stay; a
    pair that only sits somewhat nearer the other side's joints (the network wrong about one knee) is not
    exchanged."""
    from hoitg.core.fit.pose import MIRROR, limb_joints, resolve_limb_sides

    rng = np.random.default_rng(3)
    betas, rot_net, v, j, j_gt, lms, bones = scene(body, rng, perturb=False)
    same, limbs = resolve_limb_sides(lms, j, F, C)
    assert limbs == [] and same == lms
    legs = limb_joints("legs")
    assert sum(jj in legs for jj, *_ in lms) >= 4  # the test means something: both legs are seen
    crossed = [(int(MIRROR[jj]) if jj in legs else jj, x, y, w) for jj, x, y, w in lms]
    back, limbs = resolve_limb_sides(crossed, j, F, C)
    assert limbs == ["legs"] and back == lms
    # the fit to the put-back landmarks leaves the right pose alone (no legs crossed through each other)
    fit = fit_pose(body, betas, to6d(rot_net), v, j, back, F, C, bones)
    assert not fit.accepted
    # the left leg's landmarks moved 40% of the way to the right leg's joints: nearer, not exchanged
    from hoitg.core.fit.pose import project_points

    uv = project_points(j, F, C)
    left = {jj for jj in legs if "left" in JOINT_NAMES[jj]}
    nearer = [(jj, *(np.array([x, y]) + 0.4 * (uv[MIRROR[jj]] - uv[jj])), w) if jj in left else (jj, x, y, w)
              for jj, x, y, w in lms]
    kept, limbs = resolve_limb_sides(nearer, j, F, C)
    assert limbs == [] and kept == nearer


def test_the_networks_pose_is_trusted_as_far_as_its_joints_agree_with_the_landmarks(body):
    """``network_pose_trust``: 1 where the network's joints, once scaled and moved, lie on the landmarks (wherever
    the network put the body), 0 where the landmarks hold another pose, and in between along the band (the mean
    placed error computed here by numpy's least squares); and a trusted network's pose bends less."""
    from hoitg.core.fit.pose import TRUST_FULL, TRUST_NONE, network_pose_trust, project_points

    rng = np.random.default_rng(5)
    betas, rot_net, v, j, j_gt, lms, bones = scene(body, rng, perturb=True)
    uv = project_points(j, F, C)
    ids = [jj for jj, *_ in lms]
    on = [(jj, *(0.8 * uv[jj] + [40.0, -25.0]), 0.9) for jj in ids]  # the network's own pose, smaller and aside
    assert network_pose_trust(on, j, F, C) == pytest.approx(1.0)

    def placed(obs):  # independently: the least-squares scale and shift of the joints onto obs
        a = np.c_[uv[ids].reshape(-1, 1), np.tile(np.eye(2), (len(ids), 1))]
        sol = np.linalg.lstsq(a, obs.reshape(-1), rcond=None)[0]
        return np.linalg.norm((a @ sol).reshape(-1, 2) - obs, axis=1).mean() / np.ptp(obs[:, 1])

    obs = np.array([[x, y] for _, x, y, _ in lms])  # the true pose's landmarks: the network's is perturbed
    e = placed(obs)
    expected = np.clip((TRUST_NONE - e) / (TRUST_NONE - TRUST_FULL), 0, 1)
    assert network_pose_trust(lms, j, F, C) == pytest.approx(expected, abs=0.02)
    far = [(jj, x + (60.0 if k % 2 else -60.0), y, w) for k, (jj, x, y, w) in enumerate(lms)]
    assert placed(np.array([[x, y] for _, x, y, _ in far])) > TRUST_NONE
    assert network_pose_trust(far, j, F, C) == 0.0
    # mid-band: landmarks between the network's joints and the far ones whose placed error is half way (bisection
    # on the independent measure), so half the trust
    far_obs = np.array([[x, y] for _, x, y, _ in far])
    lo, hi = 0.0, 1.0
    for _ in range(40):
        t = (lo + hi) / 2
        lo, hi = (t, hi) if placed(uv[ids] + t * (far_obs - uv[ids])) < (TRUST_FULL + TRUST_NONE) / 2 else (lo, t)
    half = [(jj, *(uv[jj] + t * (far_obs[k] - uv[jj])), 0.9) for k, jj in enumerate(ids)]
    assert network_pose_trust(half, j, F, C) == pytest.approx(0.5, abs=1e-3)
    # the pose priors weighed more bend the joints less toward the same landmarks: the articulation (joints after
    # the best similarity) stays nearer the network's, the landmarks further
    loose = fit_pose(body, betas, to6d(rot_net), v, j, lms, F, C, bones)
    held = fit_pose(body, betas, to6d(rot_net), v, j, lms, F, C, bones, prior_scale=9.0)
    assert loose.accepted and held.accepted
    assert pa_mpjpe(held.joints[:22], j[:22]) < 0.85 * pa_mpjpe(loose.joints[:22], j[:22])
    assert held.error_fit_px > 2 * loose.error_fit_px


def test_a_landmark_off_the_persons_mask_loses_its_weight():
    from hoitg.core.fit.refine import landmarks_on_person
    from hoitg.core.common.work_grid import View

    view = View.from_answer((0.0, 0.0, 400.0), (500.0, 500.0), (200.0, 200.0), size=200)
    hm = np.zeros((400, 400), bool)
    hm[100:300, 150:250] = True  # the person: 200 px tall: the margin 8 px, no weight from 16 px off
    valid = view.valid((400, 400))
    lms = [(0, 200.0, 200.0, 0.9), (1, 258.0, 200.0, 0.9), (2, 262.0, 200.0, 0.9), (3, 350.0, 200.0, 0.9)]
    got = [w for *_, w in landmarks_on_person(lms, view.to_work(hm), None, valid, view)]
    assert got[0] == pytest.approx(0.9) and got[3] == 0.0  # inside; 100 px off
    assert 0.0 < got[2] < 0.6 < got[1] <= 0.9  # 12 px off: partly; 8 px off: at the margin
    assert landmarks_on_person(lms, None, None, valid, view) == lms  # no mask: kept as they are


def test_the_persons_mask_brings_back_a_limb_no_landmark_sees(body):
    """An arm turned away in the network's pose, its elbow and wrist landmarks missing: the landmarks alone
    leave it where it is; with the person's mask (rendered from the true pose) in the objective it comes
    back, and the answer reports both terms before and after."""
    from hoitg.core.fit.pose import SilhouetteTarget
    from hoitg.core.common.work_grid import View, silhouette

    rng = np.random.default_rng(11)
    betas = rng.normal(size=10) * 0.3
    w = rng.normal(size=(52, 3)) * 0.1
    w[0] = [np.pi, 0, 0]
    w[16] = [0, 0, -1.1]  # the left arm down along the body
    w[17] = [0, 0, 1.1]
    rot_gt = axis_angle_to_matrix(w)
    pelvis = np.array([0.0, 0.0, 3.0])
    v_gt, j_gt = body.forward(betas, rot_gt)
    v_gt, j_gt = v_gt + pelvis, j_gt + pelvis
    rot_net = rot_gt.copy()
    k = JOINT_NAMES.index("left_shoulder")
    rot_net[k] = axis_angle_to_matrix(np.array([0.0, 0.0, 0.9])) @ rot_net[k]  # raised sideways, in the image plane
    v, j = body.forward(betas, rot_net)
    v, j = v + pelvis, j + pelvis
    uv = j_gt[:, :2] / j_gt[:, 2:3] * F + C
    hidden = {JOINT_NAMES.index(n) for n in ("left_elbow", "left_wrist")}
    lms = [(jj, *uv[jj], 0.9) for _, jj in landmark_joint_pairs(BLAZEPOSE_NAMES) if jj not in hidden]
    view = View.from_answer((0.0, 0.0, 640.0), F, C, size=192)
    hw = silhouette(v_gt, body.faces, view)
    target = SilhouetteTarget.from_masks(hw, None, view.valid((480, 640)), view.x0, view.y0, view.k)
    arm = [JOINT_NAMES.index(n) for n in ("left_elbow", "left_wrist")]
    err = lambda jj: float(np.linalg.norm(jj[arm] - j_gt[arm], axis=1).mean())  # noqa: E731
    plain = fit_pose(body, betas, to6d(rot_net), v, j, lms, F, C)
    with_mask = fit_pose(body, betas, to6d(rot_net), v, j, lms, F, C, silhouette=target)
    assert with_mask.accepted, with_mask.reason
    before = err(j) if not plain.accepted else err(plain.joints)
    assert err(with_mask.joints) < 0.5 * before, (err(j), before, err(with_mask.joints))
    t = with_mask.terms
    assert t["silhouette_px"][1] < 0.6 * t["silhouette_px"][0] and t["landmarks_px"][1] <= t["landmarks_px"][0] + 1
    iou = lambda vv: float((silhouette(vv, body.faces, view) & hw).sum() / (silhouette(vv, body.faces, view) | hw).sum())  # noqa: E731
    assert iou(with_mask.vertices) > iou(v) + 0.03


def test_the_pose_solver_recovers_known_parameters_despite_outliers_and_keeps_its_bounds():
    """soft_l1_lm, the pose fit's solver, on a problem with a known answer: a 2D rotation, scale and shift
    of 40 points, 4 of them moved 50 px away (the soft-L1 weights must not follow them); a held parameter
    stays at its start, a bound holds."""
    from hoitg.core.fit.pose import soft_l1_lm

    rng = np.random.default_rng(3)
    src = rng.uniform(-50, 50, (40, 2))
    truth = np.array([0.4, 1.3, 12.0, -7.0])  # angle (rad), scale, dx, dy

    def warp(x, p):
        c, s = np.cos(x[0]), np.sin(x[0])
        return x[1] * p @ np.array([[c, -s], [s, c]]).T + x[2:4]

    dst = warp(truth, src) + rng.normal(0, 0.2, src.shape)
    dst[:4] += 50.0

    def residuals(X):
        return np.stack([(warp(x, src) - dst).ravel() for x in X])

    start = np.array([0.0, 1.0, 0.0, 0.0, 5.0])  # a fifth, unused parameter: held
    got = soft_l1_lm(residuals, start, np.arange(4), np.full(4, -100.0), np.full(4, 100.0), 60, f_scale=3.0)
    assert np.allclose(got[:4], truth, atol=[0.01, 0.01, 0.5, 0.5]), got
    assert got[4] == 5.0
    # the shift's x bounded at 5: it ends on the bound, the other parameters still near theirs
    lo, hi = np.array([-1.0, 0.5, -5.0, -20.0]), np.array([1.0, 2.0, 5.0, 20.0])
    bounded = soft_l1_lm(residuals, start, np.arange(4), lo, hi, 60, f_scale=3.0)
    assert bounded[2] == pytest.approx(5.0)
    assert np.all(bounded[:4] >= lo) and np.all(bounded[:4] <= hi)


def test_a_fit_can_start_where_another_ended(body):
    """``PoseFit.x`` is the fitted change itself (deforming the network's mesh by it gives the fit's mesh), and a
    fit started there (``start=``, as the fit with the person's mask starts from the landmarks' fit where its
    own start led it elsewhere) stays at that optimum and is still judged against the network's pose."""
    rng = np.random.default_rng(11)
    betas, rot_net, v, j, _, lms, bones = scene(body, rng, perturb=True)
    fit = fit_pose(body, betas, to6d(rot_net), v, j, lms, F, C, bones)
    assert fit.accepted and fit.x is not None
    v_x, j_x = deform(body, betas, rot_net, fit.x, v, j)
    assert np.abs(v_x - fit.vertices).max() < 1e-9 and np.abs(j_x - fit.joints).max() < 1e-9
    again = fit_pose(body, betas, to6d(rot_net), v, j, lms, F, C, bones, start=fit.x)
    assert again.accepted and again.error_network_px == fit.error_network_px
    assert again.error_fit_px <= fit.error_fit_px + 0.05
    assert np.linalg.norm(again.joints[:22] - fit.joints[:22], axis=1).max() < 0.005


def test_the_object_moves_with_the_pelvis_and_keeps_its_rotation(body):
    """A body turned and moved away from its landmarks is brought back as a whole; the network's object (placed
    in the camera's axes, not the body's) moves as the pelvis moved and keeps its rotation, and the rotation
    turned with the body is what the object search gets as one more hypothesis."""
    from hoitg.core.fit.object_search import Budget, rotation_hypotheses

    rng = np.random.default_rng(5)
    betas, rot_net, v, j, j_gt, lms, bones = scene(body, rng, perturb=False)
    turn = axis_angle_to_matrix(np.array([0.0, 0.35, 0.0]))  # the whole body turned 20 degrees about its pelvis
    rot_off = rot_net.copy()
    rot_off[0] = turn @ rot_net[0]
    v0, j0 = body.forward(betas, rot_off)
    move = np.array([0.06, -0.04, 0.0])
    pelvis = j[0] - j0[0] + move
    fit = fit_pose(body, betas, to6d(rot_off), v0 + pelvis, j0 + pelvis, lms, F, C, bones)
    assert fit.accepted, fit.reason
    r_obj = axis_angle_to_matrix(np.array([0.3, -0.5, 0.2]))
    t_obj = j0[0] + pelvis + np.array([0.1, 0.2, -0.35])  # held in front of the hips
    r_new, t_new = fit.move_object(r_obj, t_obj)
    assert np.array_equal(r_new, r_obj)
    assert np.allclose(t_new - fit.joints[0], t_obj - (j0[0] + pelvis), atol=1e-9)  # the same offset from the pelvis
    assert np.linalg.norm(fit.joints[0] - j[0]) < 0.03  # the pelvis came back (to its landmarks)
    turned = fit.turned_rotation(r_obj)
    assert np.allclose(turned, fit.root_rotation @ r_obj)
    # the fit undid most of the turn: the turned rotation is about 20 degrees from the network's
    angle = np.degrees(np.arccos(np.clip((np.trace(turned @ r_obj.T) - 1) / 2, -1, 1)))
    assert 12 < angle < 28, angle
    rots = rotation_hypotheses("boxlarge", r_obj, [np.array([0.0, -1.0, 0.0])], Budget(), extra=(turned,))
    assert np.array_equal(rots[0], r_obj) and np.array_equal(rots[1], turned)


def test_the_sides_are_judged_from_the_bodys_shape_not_from_where_the_network_put_it(body):
    """The network's person often sits tens of pixels off in the virtual camera: the swapped landmarks are
    still recognised once the joints are scaled and moved onto them (the raw comparison of session 16 was
    not: both labellings looked equally far off), and correct labels on a misplaced person stay as they are."""
    from hoitg.core.fit.pose import MIRROR, project_points, resolve_left_right

    rng = np.random.default_rng(3)
    betas, rot_net, v, j, j_gt, lms, bones = scene(body, rng, perturb=False)
    uv = project_points(j, F, C)
    centre = uv[[jj for jj, *_ in lms]].mean(0)
    height = np.ptp(uv[[jj for jj, *_ in lms], 1])
    # the landmarks where the network's joints would be, shrunk by 15% and 0.6 of the person's height aside
    moved = [(jj, *(centre + 0.85 * (np.array([x, y]) - centre) + [0.6 * height, 0.1 * height]), w)
             for jj, x, y, w in lms]
    flipped = [(int(MIRROR[jj]), x, y, w) for jj, x, y, w in moved]
    obs = np.array([[x, y] for _, x, y, _ in flipped])
    idx = np.array([jj for jj, *_ in flipped])
    raw, raw_swapped = (np.linalg.norm(uv[i] - obs, axis=1).mean() for i in (idx, MIRROR[idx]))
    assert raw_swapped > 0.6 * raw  # the raw test would have kept the wrong sides
    back, swapped = resolve_left_right(flipped, j, F, C)
    assert swapped and back == moved
    same, swapped = resolve_left_right(moved, j, F, C)
    assert not swapped and same == moved


def test_the_pose_fits_jacobian_is_the_derivative_of_its_residuals(body):
    """The pose fit solves with its residuals' analytic Jacobian for the joints' rotations and the placement
    (``_PoseProblem.jacobian``: each fitted joint turns what it carries about its posed place; landmarks, the
    world bones' and the depth prior's unit directions, the priors, the person's mask and outline): at random
    changes of a perturbed scene with the person's mask, every entry matches central differences (to 1e-6 of
    the largest); the shape's columns are forward differences (to 1e-3)."""
    from hoitg.core.common.work_grid import View, silhouette
    from hoitg.core.fit.pose import _PoseProblem, SilhouetteTarget

    rng = np.random.default_rng(5)
    betas, rot_net, v, j, j_gt, lms, bones = scene(body, rng, perturb=True)
    view = View.from_answer((0.0, 0.0, 640.0), F, C, size=192)
    hw = silhouette(v, body.faces, view)
    target = SilhouetteTarget.from_masks(hw, None, view.valid((480, 640)), view.x0, view.y0, view.k)
    lm = [(jj, x, y, w) for jj, x, y, w in lms if w > 0.3]
    pb = _PoseProblem(body, betas, to6d(rot_net), v, j, lm, F, C, bones, target)
    n, npose = pb.n, 3 * pb.nf + 3
    for _ in range(2):
        x = np.r_[rng.normal(0, 0.05, npose), rng.normal(0, 0.1, n - npose)]
        jac = pb.jacobian(x, np.arange(n))
        h = 1e-6
        res = pb.residuals(np.concatenate([x[None] + h * np.eye(n), x[None] - h * np.eye(n)]))
        num = ((res[:n] - res[n:]) / (2 * h)).T
        scale = np.abs(num).max()
        assert np.abs(jac[:, :npose] - num[:, :npose]).max() <= 1e-6 * scale
        assert np.abs(jac[:, npose:] - num[:, npose:]).max() <= 1e-3 * scale
        assert np.count_nonzero(jac[:, :npose].any(1)) > len(jac) // 2


def test_the_solver_raises_its_damping_until_a_step_lowers_the_cost():
    """soft_l1_lm on Rosenbrock's valley (residuals 10 (y - x^2), 1 - x; its least (1, 1)) from (0, 0), where the
    Gauss-Newton step overshoots a hundredfold: the damping grows until a step lowers the cost, and the solver
    walks the curved valley to its end. (Giving up after a fixed few raises left it at its start: a fit that
    stopped there, and where float noise decided how far a fit got.)"""
    from hoitg.core.fit.pose import soft_l1_lm

    def residuals(X):
        return np.stack([10 * (X[:, 1] - X[:, 0] ** 2), 1 - X[:, 0]], 1)

    for start in ([0.0, 0.0], [-1.2, 1.0], [2.0, -1.0]):
        got = soft_l1_lm(residuals, np.array(start), np.arange(2), np.full(2, -5.0), np.full(2, 5.0), 100,
                         f_scale=1e3)
        assert np.allclose(got, [1.0, 1.0], atol=1e-4), (start, got)


def test_the_shape_gate_takes_its_fit_in_gradually_at_its_edge(body):
    """At the edge of the shape's gate (the shape refit lowering the landmark error by just the ratio asked) a
    change of the ratio by 1e-4 moves the answer by a little, not by the whole refit (a hard gate: the body with
    or without its new shape, centimetres apart); ``soft_gate`` is 0 at the edge and all of the fit one band
    beyond."""
    import hoitg.core.fit.pose as P

    assert P.soft_gate(-0.3) == 0.0 and P.soft_gate(0.0) == 0.0 and P.soft_gate(1.0) == 1.0
    assert P.soft_gate(P.SOFT_GATE_BAND / 2) == pytest.approx(0.5)
    rng = np.random.default_rng(11)
    betas, rot_net, v, j, j_gt, lms, bones = scene(body, rng, perturb=True)
    off = np.zeros(10)
    off[:3] = [1.2, -1.2, 1.2]
    v_n, j_n = body.forward(betas + off, rot_net)
    v_n, j_n = v_n + j[0], j_n + j[0]

    def fit_with(ratio):
        keep = P.SHAPE_GATE_RATIO
        try:
            P.SHAPE_GATE_RATIO = ratio
            return fit_pose(body, betas + off, to6d(rot_net), v_n, j_n, lms, F, C, bones)
        finally:
            P.SHAPE_GATE_RATIO = keep

    pose_only, full = fit_with(-1.0), fit_with(1e9)
    assert pose_only.shape_change == 0 and full.shape_change > 0.3
    assert np.linalg.norm(full.joints[:22] - pose_only.joints[:22], axis=1).max() > 0.01
    edge = full.error_fit_px / pose_only.error_fit_px  # the ratio the refit just meets
    below, above = fit_with(edge - 1e-4), fit_with(edge + 1e-4)
    for f in (below, above):
        assert np.linalg.norm(f.joints[:22] - pose_only.joints[:22], axis=1).max() < 0.002


def _world_landmarks(knee_bend_deg: float) -> dict:
    """A person model's answer whose world landmarks (hips-centred, metres, y down) stand upright with both knees
    bent by ``knee_bend_deg`` (the shins swung forward, toward the camera), every landmark fully visible."""
    wl = np.zeros((33, 3))
    ix = {n: BLAZEPOSE_NAMES.index(n) for n in BLAZEPOSE_NAMES}
    b = np.radians(knee_bend_deg)
    for side, x in (("left", 0.1), ("right", -0.1)):
        wl[ix[f"{side}_hip"]] = [x, 0.0, 0.0]
        wl[ix[f"{side}_shoulder"]] = [x * 1.6, -0.5, 0.02]
        wl[ix[f"{side}_knee"]] = [x, 0.45, 0.0]
        wl[ix[f"{side}_ankle"]] = [x, 0.45 + 0.42 * np.cos(b), -0.42 * np.sin(b)]
        wl[ix[f"{side}_elbow"]] = [x * 2.2, -0.25, 0.0]
        wl[ix[f"{side}_wrist"]] = [x * 2.4, 0.0, 0.0]
    return {"world_landmarks_m": wl.tolist(), "landmarks_px": [[0.0, 0.0, 0.99]] * 33}


def test_a_standing_persons_torso_weighs_more_than_a_seated_ones():
    from hoitg.core.fit.pose import STANDING_TORSO_WEIGHT, TORSO_BONES, standing, world_bones

    for bend, up in ((5.0, True), (30.0, True), (60.0, False), (95.0, False)):
        p = _world_landmarks(bend)
        assert standing(np.asarray(p["world_landmarks_m"])) is up, bend
    torso = {(JOINT_NAMES.index(a), JOINT_NAMES.index(b)) for a, b in TORSO_BONES}
    for bend, k in ((5.0, STANDING_TORSO_WEIGHT), (95.0, 1.0)):
        bones = world_bones(_world_landmarks(bend))
        assert len(bones) == 12
        for a, b, d, w in bones:
            assert w == pytest.approx(0.99 * (k if (a, b) in torso else 1.0)), (bend, a, b)
            assert np.linalg.norm(d) == pytest.approx(1.0)
