"""The global object search (hoitg.core.fit.object_search): scenes rendered from known poses, searched from a
wrong start, must come back to the rendered pose; the search is deterministic and stable."""
import numpy as np
import pytest

from hoitg.core.fit.object_search import infer_contact, parse_contact, search_object
from hoitg.core.common.work_grid import rotation_from_vector
from hoitg.core.fit.scoring import contact_cm, project_silhouette

W, H = 640, 480
FOCAL = np.array([600.0, 600.0])
PRINCIPAL = np.array([W / 2, H / 2])
# the body's frame (y up, facing +z) -> the camera's (y down), facing the camera
TO_CAMERA = np.diag([1.0, -1.0, -1.0])


def adds(v_pred, v_true):
    from scipy.spatial import cKDTree

    return float(cKDTree(v_true).query(v_pred)[0].mean())


def add(v_pred, v_true):
    """ADD: the mean distance of corresponding points (for an object without symmetries)."""
    return float(np.linalg.norm(v_pred - v_true, axis=1).mean())


def diameter(v):
    return float(np.linalg.norm(v[:, None] - v[None], axis=-1).max())


def make_person():
    """The shipped body at rest (arms out), 2.6 m in front of the camera, facing it."""
    from hoitg.core.common.body import body_for_bundle
    from hoitg.core.bundle.bundle import Bundle

    bundle = Bundle.load("exports/default")
    body, why = body_for_bundle(bundle)
    assert body is not None, why
    v, j = body.forward(np.zeros(10), np.tile(np.eye(3), (52, 1, 1)))
    at = np.array([-0.15, 0.05, 2.6])
    return v @ TO_CAMERA.T + at, j @ TO_CAMERA.T + at, bundle.faces, bundle.catalog


@pytest.fixture(scope="module")
def person():
    return make_person()


def render(verts, faces):
    return project_silhouette(verts, faces, FOCAL, PRINCIPAL, (H, W))


def belly_box_scene(person):
    """-> (the search's Scene, the template, its true T) of a box held against the belly, its back face 5 mm in
    front of the skin, its mask in front of the person, touched by the hands."""
    from hoitg.core.fit.object_search import Scene
    from hoitg.core.common.joints import JOINT_NAMES

    human_v, joints, faces, catalog = person
    tmpl = catalog["boxmedium"]
    belly = joints[JOINT_NAMES.index("spine1")]
    front = float(human_v[np.linalg.norm(human_v[:, :2] - belly[:2], axis=1) < 0.05][:, 2].min())
    t_true = np.array([belly[0], belly[1], front - float(np.ptp(tmpl.vertices[:, 2])) / 2 - 0.005])
    om = render(tmpl.vertices + t_true, tmpl.faces)
    hm = render(human_v, faces) & ~om
    return Scene(tmpl.vertices, tmpl.faces, om, hm, (H, W), FOCAL, PRINCIPAL, human_v, faces, joints, ["hands"]), \
        tmpl, t_true


def search(catalog, name, r_true, t_true, r_start, t_start, human_v, human_f, joints, **kw):
    tmpl = catalog[name]
    obj_v = tmpl.vertices @ r_true.T + t_true
    hm, om = render(human_v, human_f), render(obj_v, tmpl.faces)
    # what the photo shows: the person in front of the object where they overlap
    om &= ~hm
    fit = search_object(name, tmpl.vertices, tmpl.faces, r_start, t_start, om, hm, (H, W), FOCAL, PRINCIPAL,
                        human_v, human_f, joints, **kw)
    return fit, tmpl, obj_v, om, hm


def test_a_chair_turned_90_degrees_from_the_network_is_found(person):
    human_v, joints, faces, catalog = person
    # the chair beside the person, turned 35 degrees about the vertical (its sides and back show)
    r_true = rotation_from_vector(np.array([0.0, np.radians(35), 0.0]))
    t_true = np.array([0.75, 0.35, 2.7])
    r_net = rotation_from_vector(np.array([0.0, np.radians(90), 0.0])) @ r_true
    fit, tmpl, obj_v, om, hm = search(catalog, "chairblack", r_true, t_true, r_net, t_true + [0.1, 0.0, 0.2],
                                      human_v, faces, joints, contact=[])
    got = tmpl.vertices @ fit.rotation.T + fit.translation
    err = add(got, obj_v)
    assert add(tmpl.vertices @ r_net.T + t_true, obj_v) > 0.15 * diameter(tmpl.vertices)  # the start is wrong
    # the rotation is recovered; the placement is off by what the outline cannot tell (the depth, with no
    # part touching: the person's surface next to it sets it, 10-15 cm in front of the rendered chair here)
    angle = np.degrees(np.arccos(np.clip((np.trace(fit.rotation @ r_true.T) - 1) / 2, -1, 1)))
    assert angle < 15, angle
    assert err < 0.15 * diameter(tmpl.vertices), err
    lateral = np.linalg.norm((got.mean(0) / got.mean(0)[2] - obj_v.mean(0) / obj_v.mean(0)[2])[:2]) * t_true[2]
    assert lateral < 0.03, lateral  # on the photo, within 3 cm of where it was rendered
    assert fit.source == "search" and fit.iou > 0.7


def test_a_ball_held_out_in_the_hand_ends_in_the_hand(person):
    human_v, joints, faces, catalog = person
    from hoitg.core.common.joints import JOINT_NAMES

    tip = joints[JOINT_NAMES.index("right_middle_tip")]
    ball = catalog["basketball"]
    radius = float(np.linalg.norm(ball.vertices, axis=1).max())
    t_true = tip + np.array([-0.02, -radius * 0.9, 0.0])  # resting on the hand, out at the side
    # the network put it at the waist, 60 cm away
    t_net = joints[0] + np.array([0.0, 0.0, -0.25])
    fit, tmpl, obj_v, om, hm = search(catalog, "basketball", np.eye(3), t_true, np.eye(3), t_net, human_v, faces,
                                      joints)
    assert "right_hand" in fit.contact_parts and fit.contact_source == "photo"
    got = tmpl.vertices @ fit.rotation.T + fit.translation
    hand = contact_cm(joints, got, tmpl.faces, ["right_hand"])["contact_cm"]
    assert hand < 5.0, hand
    # where on the ball the hand is, the photo cannot tell exactly: within 20% of its diameter
    assert adds(got, obj_v) < 0.2 * diameter(tmpl.vertices)
    assert fit.iou > 0.8


def test_the_same_request_gives_the_same_answer_and_tiny_changes_do_not_flip_it(person):
    human_v, joints, faces, catalog = person
    r_true = rotation_from_vector(np.array([0.2, 0.9, 0.1]))
    t_true = np.array([0.6, 0.1, 2.6])
    r_net = rotation_from_vector(np.array([1.2, 0.0, 0.4])) @ r_true
    t_net = t_true + [0.2, -0.1, 0.3]
    a = search(catalog, "suitcase", r_true, t_true, r_net, t_net, human_v, faces, joints, contact=[])[0]
    b = search(catalog, "suitcase", r_true, t_true, r_net, t_net, human_v, faces, joints, contact=[])[0]
    np.testing.assert_allclose(a.rotation, b.rotation, atol=1e-9)
    np.testing.assert_allclose(a.translation, b.translation, atol=1e-9)
    # the network's outputs moved by 1e-5: the same answer (no other hypothesis wins)
    nudged = rotation_from_vector(np.full(3, 1e-5)) @ r_net
    c = search(catalog, "suitcase", r_true, t_true, nudged, t_net + 1e-5, human_v, faces, joints, contact=[])[0]
    tmpl = catalog["suitcase"]
    assert adds(tmpl.vertices @ c.rotation.T + c.translation, tmpl.vertices @ a.rotation.T + a.translation) < 0.005
    # and the search found the rendered pose from a start 70 degrees off (up to the box's look-alike flips:
    # ADD-S, as BOP scores symmetric objects)
    assert adds(tmpl.vertices @ a.rotation.T + a.translation, tmpl.vertices @ r_true.T + t_true) < 0.1 * diameter(
        tmpl.vertices)


def test_contact_parts_from_the_photo_and_the_request(person):
    human_v, joints, faces, catalog = person
    hm = render(human_v, faces)
    # an object mask under the right hand's fingers -> the right hand; far from the body -> nothing
    uv = joints[:, :2] / joints[:, 2:3] * FOCAL + PRINCIPAL
    from hoitg.core.common.joints import JOINT_NAMES

    x, y = uv[JOINT_NAMES.index("right_middle_tip")].astype(int)
    om = np.zeros((H, W), bool)
    om[y:y + 30, x - 15:x + 15] = True
    om &= ~hm
    assert infer_contact(joints, om, hm, FOCAL, PRINCIPAL) == ["right_hand"]
    far = np.zeros((H, W), bool)
    far[10:40, 600:630] = True
    assert infer_contact(joints, far, hm, FOCAL, PRINCIPAL) == []
    assert parse_contact("pelvis, left_hand") == ["left_hand", "pelvis"]
    assert parse_contact("none") == []
    assert parse_contact(None) is None
    with pytest.raises(ValueError, match="contact takes .* not 'elbow'"):
        parse_contact("hands,elbow")


def test_a_mask_cut_from_a_box_finds_the_hand_that_holds_the_object(person):
    """A held object's box covers the hand; the mask GrabCut cuts in it leaves the person's pixels out, so the
    mask stops short of the fingers. From the mask alone no part touches it; with the box (the person's pixels
    inside it may be the object's), the holding hand does, and only that one."""
    human_v, joints, faces, catalog = person
    hm = render(human_v, faces)
    from hoitg.core.fit.object_search import HAND_JOINTS

    uv = joints[:, :2] / joints[:, 2:3] * FOCAL + PRINCIPAL
    hand = uv[HAND_JOINTS["right"]]
    x, y = hand[:, 0].mean(), hand[:, 1].max()  # under the hand's lowest point
    height = float(np.ptp(np.nonzero(hm.any(1))[0]))
    om = np.zeros((H, W), bool)
    gap = int(0.1 * height)  # the object 10% of the person's height below the hand, as a cut mask leaves it
    om[int(y) + gap:int(y) + gap + 40, int(x) - 20:int(x) + 20] = True
    om &= ~hm
    assert om.sum() > 500
    assert infer_contact(joints, om, hm, FOCAL, PRINCIPAL) == []
    box = [x - 25, y - 10, 50, gap + 50]  # the box the user drew: the object and the fingers on it
    assert infer_contact(joints, om, hm, FOCAL, PRINCIPAL, box=box) == ["right_hand"]
    elsewhere = [10, 10, 40, 40]  # a box away from the person adds nothing
    assert infer_contact(joints, om, hm, FOCAL, PRINCIPAL, box=elsewhere) == []


def test_grabcut_from_a_box_is_the_same_every_time():
    """The same photo and box give the same mask, call after call and on the service's worker threads
    (GrabCut's k-means draws from OpenCV's thread-local generator, which the cut seeds)."""
    from concurrent.futures import ThreadPoolExecutor

    import cv2

    from hoitg.core.masks.segment import grabcut_object

    rng = np.random.default_rng(5)
    img = cv2.GaussianBlur(rng.integers(0, 255, (240, 320, 3), dtype=np.uint8), (0, 0), 3)
    cv2.circle(img, (170, 120), 45, (200, 60, 40), -1)
    disc = np.zeros((240, 320), np.uint8)
    cv2.circle(disc, (170, 120), 45, 1, -1)
    first, how = grabcut_object(img, [110, 60, 120, 120], None)
    assert how == "grabcut" and (first & disc.astype(bool)).sum() / (first | disc.astype(bool)).sum() > 0.9

    def again(_):
        cv2.randu(np.zeros((50, 50), np.float32), 0, 1)  # something else drew from the generator
        return grabcut_object(img, [110, 60, 120, 120], None)[0]
    with ThreadPoolExecutor(4) as ex:
        for got in ex.map(again, range(8)):
            assert np.array_equal(got, first)


def test_the_search_mesh_keeps_the_outline_with_fewer_triangles():
    from scipy.spatial.transform import Rotation

    from hoitg.core.bundle.catalog import load_catalog
    from hoitg.core.fit.object_search import coarse_mesh
    from hoitg.core.common.work_grid import View, silhouette

    chair = load_catalog()["chairwood"]
    v, f = coarse_mesh(chair.vertices, chair.faces)
    assert len(f) <= 1500 < len(chair.faces)
    grid = View.from_answer((0, 0, 400), [800, 800], [200, 200], 128)
    for r in Rotation.random(10, random_state=1).as_matrix():
        t = np.array([0, 0, 3.0])
        a, b = silhouette(chair.vertices @ r.T + t, chair.faces, grid), silhouette(v @ r.T + t, f, grid)
        assert (a & b).sum() / (a | b).sum() > 0.9


def test_the_person_moves_out_of_an_object_that_sinks_into_it(person):
    """The joint step: a box pressed 3 cm into the belly; where moving the person costs no mask agreement it
    moves out (penetration under the tolerance, by at most 5 cm, against the body's normal there), where it
    would cost agreement it stays."""
    from hoitg.core.fit.object_search import ObjectFit, PENETRATION_TOL_M, Scene, separate
    from hoitg.core.common.joints import JOINT_NAMES

    human_v, joints, faces, catalog = person
    tmpl = catalog["boxmedium"]
    belly = joints[JOINT_NAMES.index("spine1")]
    front = float(human_v[np.linalg.norm(human_v[:, :2] - belly[:2], axis=1) < 0.05][:, 2].min())  # nearest skin
    half = float(np.ptp(tmpl.vertices[:, 2])) / 2
    t = np.array([belly[0], belly[1], front - half + 0.03])  # its back face 3 cm under the skin
    r = np.eye(3)
    obj_v = tmpl.vertices @ r.T + t
    hm, om = render(human_v, faces), render(obj_v, tmpl.faces) & ~render(human_v, faces)
    scene = Scene(tmpl.vertices, tmpl.faces, om, hm, (H, W), FOCAL, PRINCIPAL, human_v, faces, joints, ["hands"])
    pen = float(scene.penetration(scene.pts @ r.T + t).max())
    assert pen > 0.02
    fit = ObjectFit(r, t, 0.5, 0.5, None, pen, "search", ["hands"], "request")
    moved = separate(scene, fit, lambda d: 0.0)
    assert moved.human_shift is not None and moved.penetration_m <= PENETRATION_TOL_M
    assert 0.01 <= np.linalg.norm(moved.human_shift) <= 0.05 and moved.human_shift[2] > 0  # away from the box
    assert np.array_equal(moved.rotation, r) and np.array_equal(moved.translation, t)  # the object stays
    kept = separate(scene, fit, lambda d: 0.05)  # every move would cost the person's agreement
    assert kept is fit


def test_an_object_sunk_into_the_body_is_fitted_out_against_it(person):
    """A box whose mask shows it against the belly, started 4.5 cm under the skin: the wall fit alone brings its
    dense samples out (penetration under the tolerance) and raises its score; the whole settling step (the push
    out, then the wall fit) moves it toward the camera by about that much with its outline kept; a pose that
    does not sink in comes back as it is."""
    from hoitg.core.fit.object_search import ObjectFit, PENETRATION_TOL_M, Scene, _wall_fit, score_pose, settle
    from hoitg.core.common.joints import JOINT_NAMES

    human_v, joints, faces, catalog = person
    tmpl = catalog["boxmedium"]
    belly = joints[JOINT_NAMES.index("spine1")]
    front = float(human_v[np.linalg.norm(human_v[:, :2] - belly[:2], axis=1) < 0.05][:, 2].min())
    half = float(np.ptp(tmpl.vertices[:, 2])) / 2
    r = np.eye(3)
    t_true = np.array([belly[0], belly[1], front - half - 0.005])  # its back face 5 mm in front of the skin
    om = render(tmpl.vertices @ r.T + t_true, tmpl.faces)  # in front of the person
    hm = render(human_v, faces) & ~om
    scene = Scene(tmpl.vertices, tmpl.faces, om, hm, (H, W), FOCAL, PRINCIPAL, human_v, faces, joints, ["hands"])

    def fit_at(t):
        s, iou, c, pen = score_pose(scene, r, t)
        return ObjectFit(r, t, s, iou, c, pen, "search", ["hands"], "request")

    def dense_pen(f):
        return float(scene.penetration(scene.pts_dense @ f.rotation.T + f.translation).max())

    sunk = fit_at(t_true + np.array([0.0, 0.0, 0.045]))
    assert dense_pen(sunk) > 0.03
    walled = _wall_fit(scene, sunk)
    assert dense_pen(walled) <= PENETRATION_TOL_M and walled.score > sunk.score
    out = settle(scene, sunk)
    assert dense_pen(out) <= PENETRATION_TOL_M
    assert -0.07 < out.translation[2] - sunk.translation[2] < -0.025  # toward the camera
    assert np.linalg.norm(out.translation[:2] - sunk.translation[:2]) < 0.01
    assert out.iou >= sunk.iou - 0.02 and out.score > walled.score
    free = fit_at(t_true - np.array([0.0, 0.0, 0.02]))
    assert _wall_fit(scene, free) is free and settle(scene, free) is free


def test_of_two_look_alike_poses_the_upright_one_is_chosen(person):
    """A box standing beside the person, turned 20 degrees: upside down its outline is nearly the same; the upright
    prior (the catalog's objects stand and are held with their up along a vertical) picks the pose standing up,
    which is also the nearer one (ADD-S). Without the prior (W_UPRIGHT 0) this scene ends upside down (171
    degrees, ADD-S 17% of the diameter)."""
    human_v, joints, faces, catalog = person
    r_true = rotation_from_vector(np.array([0.0, np.radians(20), 0.0]))
    t_true = np.array([0.75, 0.4, 2.8])
    r_net = rotation_from_vector(np.array([2.0, 0.5, 1.0]))  # the network's: far off
    fit, tmpl, obj_v, om, hm = search(catalog, "boxmedium", r_true, t_true, r_net, t_true + [0.1, 0.0, 0.2],
                                      human_v, faces, joints, contact=[])
    from hoitg.core.bundle.symmetry import template_symmetry

    # the object's up in the camera (y down), of the look-alike poses the one standing most (a box turned over
    # stands as well: its symmetry says so)
    ups = (fit.rotation @ template_symmetry(tmpl.vertices, tmpl.faces).rotations) @ np.array([0.0, -1.0, 0.0])
    tilt = np.degrees(np.arccos(np.clip(-ups[:, 1], -1, 1))).min()
    assert tilt < 10, tilt
    assert adds(tmpl.vertices @ fit.rotation.T + fit.translation, obj_v) < 0.15 * diameter(tmpl.vertices)
    assert fit.iou > 0.85


def test_an_untrusted_network_candidate_pays_for_lying_far_from_the_touching_parts():
    """The network's candidate carries the interaction it predicted only as far as it is trusted: lost (it agrees
    with the mask under TRUST_FROM), a pose far from every touching part pays what a search candidate would
    (beyond a wider tolerance, NETWORK_CONTACT_TOL_M); trusted, nothing."""
    from hoitg.core.fit.object_search import NETWORK_CONTACT_TOL_M, W_CONTACT, W_NETWORK, network_score

    assert NETWORK_CONTACT_TOL_M == pytest.approx(0.10)
    assert network_score(0.6, 0.0, 0.0, 0.0, 0.30) == pytest.approx(0.6 - W_CONTACT)  # 20 cm over: the whole cost
    assert network_score(0.6, 0.0, 0.0, 0.0, 0.09) == pytest.approx(0.6)  # within 10 cm: none
    # half trusted, 15 cm away: half of the cost of 5 cm over the tolerance (W_CONTACT * 5/10)
    assert network_score(0.65, 0.5, 0.0, 0.0, 0.15) == pytest.approx(0.65 + 0.5 * W_NETWORK - 0.5 * W_CONTACT * 0.5)
    assert network_score(0.8, 1.0, 0.0, 0.0, 0.50) == pytest.approx(0.8 + W_NETWORK)  # trusted: none
    assert network_score(0.6, 0.0, 0.0, 0.0, None) == pytest.approx(0.6)  # no touching parts


def test_the_upright_penalty_grows_with_the_tilt_from_the_nearer_vertical():
    from hoitg.core.fit.object_search import UPRIGHT_TOL_DEG, W_UPRIGHT, Scene

    scene = Scene.__new__(Scene)  # only the verticals matter here
    scene.up_dirs, scene.sphere = [np.array([0.0, -1.0, 0.0]), np.array([np.sin(0.5), -np.cos(0.5), 0.0])], False
    scene.tilt_turns = None  # a template without symmetry
    tilts = np.radians([0.0, UPRIGHT_TOL_DEG, 60.0, 90.0, 180.0])
    rots = np.stack([rotation_from_vector(np.array([0.0, 0.0, -a])) for a in tilts])  # turned away from both
    pen = scene.upright_penalty(rots)
    # tilted from the camera's vertical by a; from the person's (0.5 rad the other way) by a + 28.6 degrees
    assert pen[0] == 0 and abs(pen[1]) < 1e-12
    assert np.isclose(pen[2], W_UPRIGHT * (60 - UPRIGHT_TOL_DEG) / (90 - UPRIGHT_TOL_DEG))
    assert np.isclose(pen[3], W_UPRIGHT) and np.isclose(pen[4], W_UPRIGHT)
    scene.sphere = True
    assert not scene.upright_penalty(rots).any()


def test_the_refined_few_are_the_best_scored_though_most_penetrations_are_never_computed(person):
    """``_best_scored`` ranks candidates by an upper bound (the score without its penetration term) and computes
    the penetration (2,000 nearest-vertex queries) only while a candidate can still enter the best n: on a box
    in front of the belly placed at 24 depths and offsets, some sunk deep into the body, its best n are those of
    scoring every candidate in full (the same scores to the bit, the same order), with fewer penetrations
    computed; ``score_pose(beat=)`` skips only candidates whose score could not exceed ``beat``."""
    from hoitg.core.fit.object_search import W_PENETRATION, _best_scored, score_pose

    scene, tmpl, t_true = belly_box_scene(person)
    rng = np.random.default_rng(3)
    cands = [(rotation_from_vector(rng.normal(size=3) * 0.1), t_true + np.r_[rng.normal(size=2) * 0.03, dz])
             for dz in np.linspace(-0.04, 0.12, 24)]
    full = {k: score_pose(scene, *c) for k, c in enumerate(cands)}
    assert max(v[3] for v in full.values()) > 0.05  # some sink deep: their penetration's cost reorders them
    calls = []
    sunk = scene.sunk_m
    scene.sunk_m = lambda r, t: calls.append(1) or sunk(r, t)
    for n in (1, 3, 8):
        calls.clear()
        top, scored = _best_scored(scene, cands, range(len(cands)), n)
        assert top == sorted(((v[0], k) for k, v in full.items()), reverse=True)[:n]
        assert all(scored[k] == full[k] for k in scored)
        assert len(calls) == len(scored) < len(cands)
    for k, (s, iou, c, pen) in full.items():
        assert score_pose(scene, *cands[k], beat=s - 1e-6) == (s, iou, c, pen)
        # the bound is the score plus the penetration's cost, at most W_PENETRATION
        assert score_pose(scene, *cands[k], beat=s + W_PENETRATION + 1e-6) == (None, iou, c, None)


def test_of_a_symmetric_objects_look_alike_poses_the_answer_is_the_one_nearest_the_networks(person):
    """A box turned over is the same box: the network's start is the rendered pose turned over (and 6 degrees off);
    the search answers that turned-over pose, not the rendered one, and with fewer hypotheses than an object
    without symmetry gets (one of each look-alike set, as densely)."""
    from hoitg.core.bundle.symmetry import axis_rotation, template_symmetry
    from hoitg.core.fit.object_search import Budget, rotation_hypotheses

    human_v, joints, faces, catalog = person
    r_true = rotation_from_vector(np.array([0.0, np.radians(25), 0.0]))
    t_true = np.array([0.75, 0.4, 2.8])
    r_net = rotation_from_vector(np.array([0.06, 0.05, 0.0])) @ r_true @ axis_rotation([1, 0, 0], 180)
    fit, tmpl, obj_v, om, hm = search(catalog, "boxmedium", r_true, t_true, r_net, t_true + [0.05, 0.0, 0.1],
                                      human_v, faces, joints, contact=[])
    angle = lambda a, b: np.degrees(np.arccos(np.clip((np.trace(a @ b.T) - 1) / 2, -1, 1)))  # noqa: E731
    assert angle(fit.rotation, r_net) < 12 and angle(fit.rotation, r_true) > 160
    # correct by ADD-S (BOP's: under 10% of the diameter; the start's 10 cm of depth the outline cannot tell)
    assert adds(tmpl.vertices @ fit.rotation.T + fit.translation, obj_v) < 0.1 * diameter(tmpl.vertices)
    sym = template_symmetry(tmpl.vertices, tmpl.faces)
    assert sym.angle_deg(fit.rotation, r_true) < 10  # modulo the symmetry, the rendered pose
    ups = [np.array([0.0, -1.0, 0.0])]
    box = rotation_hypotheses("boxmedium", np.eye(3), ups, Budget(), 0, (), sym)
    plain = rotation_hypotheses("chairblack", np.eye(3), ups, Budget(), 0, (), None)
    assert len(plain) == 1 + 24 + 240 and len(box) == 1 + 12 + 60


def test_the_facing_penalty_grows_as_a_seat_turns_from_the_way_its_sitter_faces(sitter):
    """A chair's catalog front (+z: the seat away from its back) turned about the person's vertical: none up to
    FACING_TOL_DEG from the way the person faces, then growing to W_FACING at 180 degrees; none where the person
    neither sits on it nor leans back against it, and none for an object without a declared front."""
    from hoitg.core.fit.object_search import FACING_TOL_DEG, W_FACING, Scene
    from hoitg.core.fit.scoring import body_axes

    _, joints, _, catalog = sitter
    up, _, forward = body_axes(joints)
    assert forward[2] < -0.99  # the fixture's person faces the camera (-z)
    front = catalog["chairblack"].front
    assert front is not None and np.allclose(front, [0, 0, 1])
    scene = Scene.__new__(Scene)
    scene.facing = (front, up, forward)
    # turned about the vertical by a from facing the camera (the chair turned 180 degrees about y faces it)
    angles = np.radians([0.0, FACING_TOL_DEG - 5, 90.0, 135.0, 180.0])
    rots = np.stack([rotation_from_vector(np.array([0.0, np.pi + a, 0.0])) for a in angles])
    pen = scene.facing_penalty(rots)
    assert pen[0] == 0 and pen[1] == 0
    assert np.isclose(pen[2], W_FACING * (90 - FACING_TOL_DEG) / (180 - FACING_TOL_DEG))
    assert np.isclose(pen[3], W_FACING * (135 - FACING_TOL_DEG) / (180 - FACING_TOL_DEG))
    assert np.isclose(pen[4], W_FACING)
    # a front turned up to the vertical (the chair on its back): counted as 90 degrees off
    lying = rotation_from_vector(np.array([np.pi / 2, 0.0, 0.0])) @ rots[0]
    assert np.isclose(scene.facing_penalty(lying)[0], pen[2])
    scene.facing = None
    assert not scene.facing_penalty(rots).any()


@pytest.fixture(scope="module")
def sitter():
    """The shipped body sitting (hips and knees bent 90 degrees), upright and facing the camera 2.6 m away (the
    body model's own frame is the camera's way round: y down, facing -z)."""
    from hoitg.core.common.body import body_for_bundle
    from hoitg.core.common.geometry import axis_angle_to_matrix
    from hoitg.core.bundle.bundle import Bundle
    from hoitg.model.body.joints import SMPLH_JOINT_NAMES

    bundle = Bundle.load("exports/default")
    body, why = body_for_bundle(bundle)
    assert body is not None, why
    rot = np.tile(np.eye(3), (52, 1, 1))
    for side in ("left", "right"):
        rot[SMPLH_JOINT_NAMES.index(f"{side}_hip")] = axis_angle_to_matrix(np.array([-np.pi / 2, 0.0, 0.0]))
        rot[SMPLH_JOINT_NAMES.index(f"{side}_knee")] = axis_angle_to_matrix(np.array([np.pi / 2, 0.0, 0.0]))
    v, j = body.forward(np.zeros(10), rot)
    at = np.array([-0.1, -0.1, 2.6])
    return v + at, j + at, bundle.faces, bundle.catalog


def test_a_chair_under_a_sitter_ends_facing_the_way_the_sitter_faces(sitter):
    """A person sitting on a chair, both facing the camera: seen from the front the person hides the chair's back,
    and a chair turned 180 degrees (its back in front of the person, hidden where the photo shows the person) has
    nearly the same outline. From the network's start turned that way, with the pelvis touching, the search
    ends facing the sitter's way (the facing prior, the catalog's front), the chair where it was rendered (ADD-S
    3.8% of its diameter). Without the front (no prior) it keeps the network's chair, facing away (8.3%)."""
    human_v, joints, faces, catalog = sitter
    tmpl = catalog["chairblack"]
    r_true = rotation_from_vector(np.array([0.0, np.pi, 0.0]))  # its front (+z) towards the camera
    # the seat (in the template: the parts in front of the back, at -z) under the thighs, its rear under the
    # buttocks (y down: the body's lowest point over the seat), its top touching them
    tv = tmpl.vertices
    seat = tv[tv[:, 2] > -0.1]
    seat_top = seat[:, 1].min()
    centre = np.array([(seat[:, 0].min() + seat[:, 0].max()) / 2, seat_top, (seat[:, 2].min() + seat[:, 2].max()) / 2])
    pelvis = joints[0]
    under = human_v[(np.abs(human_v[:, 0] - pelvis[0]) < 0.2) & (np.abs(human_v[:, 2] - pelvis[2]) < 0.1)]
    buttocks = under[:, 1].max()
    t_true = np.array([pelvis[0], buttocks + 0.005, pelvis[2] - 0.12]) - r_true @ centre
    r_net = rotation_from_vector(np.array([0.0, 0.0, 0.0]))  # the network's: its back towards the camera
    fit, tmpl, obj_v, om, hm = search(catalog, "chairblack", r_true, t_true, r_net, t_true, human_v, faces, joints,
                                      contact=["pelvis"], front=tmpl.front)
    facing = fit.rotation @ tmpl.front
    assert facing[2] < -np.cos(np.radians(30)), facing  # towards the camera, as the person
    assert adds(tmpl.vertices @ fit.rotation.T + fit.translation, obj_v) < 0.06 * diameter(tmpl.vertices)


@pytest.mark.parametrize("name,parts", [("chairblack", ["pelvis"]), ("boxmedium", ["hands"]),
                                        ("stool", ["left_hand", "pelvis"])])
def test_the_local_fits_jacobian_is_the_derivative_of_its_residuals(sitter, name, parts):
    """The search's local fit solves with the residuals' analytic Jacobian (``_local_terms``: silhouette, the
    mask's outline on the projected hull, contact, penetration, depth order): at random poses near a rendered
    object beside a sitting person, every row matches central differences (to 1e-3 of the largest entry)."""
    from hoitg.core.fit.object_search import Scene, _local_terms

    human_v, joints, faces, catalog = sitter
    tmpl = catalog[name]
    r_true = rotation_from_vector(np.array([0.1, np.pi * 0.8, 0.05]))
    t_true = joints[0] + np.array([0.05, 0.25, -0.1])
    hm, om = render(human_v, faces), render(tmpl.vertices @ r_true.T + t_true, tmpl.faces)
    om &= ~hm
    scene = Scene(tmpl.vertices, tmpl.faces, om, hm, (H, W), FOCAL, PRINCIPAL, human_v, faces, joints, parts,
                  contact_all=len(parts) == 1)
    r0 = rotation_from_vector(np.array([0.05, np.pi * 0.75, 0.0]))
    t0 = t_true + np.array([0.03, -0.02, 0.05])
    pts, px_per_m = scene.pts[::3], float(scene.fine.fx / t0[2])
    rng = np.random.default_rng(0)
    for _ in range(2):
        x = rng.normal(0, 0.05, 6)
        res, jac = _local_terms(scene, x, r0, t0, pts, px_per_m)
        num = np.zeros_like(jac)
        for c in range(6):
            e = np.zeros(6)
            e[c] = 1e-6
            num[:, c] = (_local_terms(scene, x + e, r0, t0, pts, px_per_m)[0]
                         - _local_terms(scene, x - e, r0, t0, pts, px_per_m)[0]) / 2e-6
        assert np.abs(jac - num).max() <= 1e-3 * np.abs(num).max(), np.abs(jac - num).max()
        assert np.count_nonzero(jac.any(1)) >= 50  # not a trivial zero: the outline rows all carry one


def test_the_answer_is_chosen_among_the_contenders_once_each_is_settled(person):
    """Of two contenders for a box on the belly, one pushed 4.5 cm into the body scores below one 1 cm to the
    side and turned (no penetration), but once settled (out of the body) it scores above: the chosen answer is
    the settled one (choosing first, then settling the winner, took the turned box); a contender that could not
    win even with all its penetration's cost taken back is not settled at all."""
    from hoitg.core.fit.object_search import ObjectFit, _settled_best, score_pose, settle
    import hoitg.core.fit.object_search as OS

    scene, tmpl, t_true = belly_box_scene(person)

    def fit_at(r, t):
        s, iou, c, pen = score_pose(scene, r, t)
        return ObjectFit(r, t, s, iou, c, pen, "search", ["hands"], "request")

    sunk = fit_at(np.eye(3), t_true + [0.0, 0.0, 0.045])
    turned = fit_at(rotation_from_vector(np.array([0.0, 0.0, 0.1])), t_true + [0.01, 0.0, -0.01])
    far = fit_at(rotation_from_vector(np.array([0.0, 0.0, 0.6])), t_true + [0.08, 0.0, -0.01])
    assert sunk.score < turned.score < settle(scene, sunk).score and turned.penetration_m == 0
    settled = []
    real = OS.settle
    try:
        OS.settle = lambda sc, f: settled.append(f) or real(sc, f)
        best = _settled_best(scene, [far, sunk, turned])
    finally:
        OS.settle = real
    assert best.score == settle(scene, sunk).score and best.penetration_m < sunk.penetration_m
    assert np.linalg.norm(best.translation[:2] - t_true[:2]) < 0.01
    assert not any(f is far for f in settled) and any(f is sunk for f in settled)


def test_the_grids_see_a_pose_stick_out_of_a_mostly_hidden_objects_mask(person):
    """A chair whose upper 80% the person hides (the photo's mask: its legs, 13% of it): poses moved 15-35 cm
    sideways stick out of the visible mask's box. The search's IoU on its grid, which reaches half the object's
    projected size beyond the mask's side, stays near the photo's own IoU (the full-resolution render), where a
    grid of 1.8x the mask's side alone overstated them by 0.07 on average (0.19 for a true 0.10)."""
    import hoitg.core.fit.object_search as OS
    from hoitg.core.fit.object_search import Scene, _fine_iou

    human_v, joints, faces, catalog = person
    tmpl = catalog["chairblack"]
    tv = tmpl.vertices
    r = rotation_from_vector(np.array([0.0, np.pi, 0.0]))
    t = np.array([0.0, 0.2, 3.0]) - r @ tv.mean(0)
    whole = render(tv @ r.T + t, tmpl.faces)
    ys, _ = np.nonzero(whole)
    low = np.arange(H)[:, None] >= ys.min() + 0.8 * np.ptp(ys)
    om, hm = whole & low, render(human_v, faces) | (whole & ~low)
    assert 0.08 < om.sum() / whole.sum() < 0.2
    moves = [[0.15, 0, 0], [0.2, 0, 0], [0.25, 0, 0], [0.3, 0, 0], [0.35, 0, 0], [-0.2, 0, 0], [-0.3, 0, 0]]
    region = ~(hm & ~om)
    photo = []
    for m in moves:
        sil = render(tv @ r.T + t + m, tmpl.faces)
        photo.append(float((sil & om & region).sum() / ((sil | om) & region).sum()))

    def overstated(share):
        keep = OS.OBJECT_EXTENT_SHARE
        try:
            OS.OBJECT_EXTENT_SHARE = share
            scene = Scene(tv, tmpl.faces, om, hm, (H, W), FOCAL, PRINCIPAL, human_v, faces, joints, ["hands"])
        finally:
            OS.OBJECT_EXTENT_SHARE = keep
        return np.mean([_fine_iou(scene, r, t + m) - p for m, p in zip(moves, photo)])

    now, mask_only = overstated(OS.OBJECT_EXTENT_SHARE), overstated(0.0)
    assert now < 0.05 and now < 0.7 * mask_only, (now, mask_only)
