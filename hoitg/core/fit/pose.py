"""The pose stage of the refinement: the body's pose fitted to the person's 2D landmarks (the
person model's BlazePose-33, or a request's COCO-17 / BlazePose-33 ``keypoints``), torch-free.

Start: the network's pose (its ``pose6d`` and ``betas`` outputs) and its mesh. Unknowns: a
rotation change (axis-angle) of 16 body joints (pelvis, spine, neck, head, hips, knees, ankles,
shoulders, elbows) and a translation of the whole body. Terms (Levenberg-Marquardt with soft-L1 weights):

- the visible landmarks' reprojection with the answer's camera (px, weighted by visibility);
- with the person model's metric "world" landmarks, the directions of 12 bones (upper and lower
  arms and legs, shoulders, hips, both sides of the torso) in the camera's axes: they carry the
  depth that one view lacks (a standing person's torso bones three times: ``standing``);
- with the person's mask (``SilhouetteTarget``, from the refinement's work grid), two silhouette terms
  over 180 body vertices (each carried by the joint that skins it most) and 100 points of the mask's
  outline: vertices that project off the person's pixels (the object's pixels count as the person's:
  it may hide the person), and outline points (away from the object and the photo's border) farther from
  the body than the vertices' spacing (nearest vertex fixed per iteration, as in ICP); together they weigh
  like 15 landmarks each;
- a prior toward the network's pose (stronger for the pelvis and spine than for the limbs), and toward
  the network's depth of each of the 12 bones (the depth component of its direction): one view says
  little about depth, and 2D evidence alone bent limbs through depth (on renders, where the network's pose
  is good, PA-MPJPE rose by 15%); the world landmarks' bone directions, where present, pull the other way.

BlazePose now and then exchanges left and right (a back view taken for a front view):
``resolve_left_right`` gives the landmarks the sides the network's joints explain far better, and the
world landmarks are then left out.

Landmarks move with the joint they are attached to (a joint with its parent's bone; the face and
foot keypoints with the head and feet), so one evaluation is forward kinematics over 22 joints. The
Jacobian is analytic for the joints' rotations and the placement (``_PoseProblem.jacobian``: a change of a
joint's rotation turns every point it carries about the joint's posed place; through the projection, the
bones' unit directions, the priors, the mask's distance map and outline pairs), forward differences (one
batched evaluation) for the shape: with differences for all (session 20 and before) a 1e-6 change of the
network's outputs moved fits across the distance maps' pixel cells and answers elsewhere (docs/SERVICE.md,
"Reproducibility").

Then, where the landmarks still disagree by more than their noise, the body's 10 shape coefficients
are fitted with the joints (a prior toward the network's shape; kept only where that lowers the
error by a further 10%): a person's proportions (shoulder width, limb lengths, the face against the
ears) are not the network's.

The fitted change is applied to the **network's own mesh** as a deformation: every joint's rigid
change between the network's pose and the fitted pose, blended by the skinning weights, moves the
network's vertices (and a fitted shape's change of the rest mesh, turned with them); where the evidence agrees with the network
its mesh is kept exactly. The fit is kept when it lowers the error (the landmarks' mean reprojection
error, plus the silhouette's mean error with the mask) by at least 20% and 1.5% of the person's height
(the landmarks' noise is about 1%) without raising the landmarks' own error beyond that noise; without a
mask, a fit that lowers the person mask's agreement by more than 0.02 is refused. The answer says which
pose it returns (``human.pose_source``) and each term's error before and after (``terms``).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from hoitg.core.common.body import BodyLBS
from hoitg.core.common.geometry import apply_similarity, axis_angle_to_matrix, procrustes, project_points, rot6d_to_matrix
from hoitg.core.common.joints import BLAZEPOSE_NAMES, JOINT_NAMES, SMPLH_JOINT_NAMES, TO_JOINT
from hoitg.core.common.work_grid import (dist_transform_to, left_jacobian, mask_boundary, pair_sq_dist, pinhole_jacobian,
                                         sample_bilinear, sample_bilinear_grad)

FIT_JOINTS = [SMPLH_JOINT_NAMES.index(n) for n in (
    "pelvis", "left_hip", "right_hip", "spine1", "left_knee", "right_knee", "spine2", "left_ankle", "right_ankle",
    "spine3", "neck", "head", "left_shoulder", "right_shoulder", "left_elbow", "right_elbow")]
# prior weight, px of residual per radian of change
PRIOR_PX_PER_RAD = {"pelvis": 20.0, "spine1": 15.0, "spine2": 15.0, "spine3": 15.0, "neck": 8.0, "head": 5.0}
LIMB_PRIOR_PX_PER_RAD = 8.0
WORLD_PX = 40.0  # weight of a unit bone-direction error, in px
DEPTH_PRIOR_PX = 30.0  # weight of a change of a bone's depth component (unit direction) from the network's, px
# the network's pose trusted (``network_pose_trust``) where its joints, scaled and moved onto the landmarks, lie within
# TRUST_FULL of the person's height of them, none from TRUST_NONE; its pose priors (per radian and the bones'
# depths) then weigh up to 1 + TRUST_GAIN times as much
TRUST_FULL, TRUST_NONE, TRUST_GAIN = 0.03, 0.06, 8.0
BODY_JOINTS = 22  # forward kinematics during the fit stops at the wrists
LM_MAX_DAMPING = 1e4  # soft_l1_lm raises a step's damping (times the normal equations' diagonal) up to this
F_SCALE_PX = 3.0  # residuals beyond ~3 px count less and less (soft L1)
GATE_RATIO = 0.8
GATE_HEIGHT_FRACTION = 0.015  # above the landmarks' own noise (~1% of the person's height)
GATE_IOU_DROP = 0.02
SHAPE_PX_PER_UNIT = 12.0  # prior toward the network's shape: px of residual per unit of each coefficient
SHAPE_GATE_RATIO = 0.9  # the shape is refitted only where that lowers the landmark error by 10% more
SHAPE_LIMIT = 1.5  # the largest change of a shape coefficient
# a person standing (knees bent under STANDING_KNEE_DEG in the world landmarks): the torso's lean in depth is what
# the world landmarks tell best and one view least; their torso bones weigh STANDING_TORSO_WEIGHT times more
STANDING_KNEE_DEG = 40.0
STANDING_TORSO_WEIGHT = 3.0
TORSO_BONES = {("left_shoulder", "left_hip"), ("right_shoulder", "right_hip")}
SOFT_GATE_BAND = 0.2  # a gate cleared by less than this share of its threshold takes its fit in part (``soft_gate``)
BONES = [("left_shoulder", "left_elbow"), ("left_elbow", "left_wrist"), ("right_shoulder", "right_elbow"),
         ("right_elbow", "right_wrist"), ("left_hip", "left_knee"), ("left_knee", "left_ankle"),
         ("right_hip", "right_knee"), ("right_knee", "right_ankle"), ("left_shoulder", "right_shoulder"),
         ("left_hip", "right_hip"), ("left_shoulder", "left_hip"), ("right_shoulder", "right_hip")]


def attachments(body: BodyLBS) -> np.ndarray:
    """For each of the 73 joints, the joint whose rigid motion moves it: a skeleton joint moves
    with its parent's bone (the pelvis with itself), a vertex keypoint with the joint that skins
    it most (the head for the face, the feet for toes and heels). Computed once per body (a 21 x V x J
    product: 13 ms a fit otherwise, and a request runs two or three fits), read-only."""
    att = getattr(body, "_pose_attachments", None)
    if att is None:
        att = np.array([max(p, 0) for p in body.parents] + [0] * (len(JOINT_NAMES) - len(body.parents)))
        w = body.keypoint_regressor @ body.lbs_weights.astype(np.float64)  # [21, J]
        att[len(body.parents):] = np.argmax(w, 1)  # finger tips: their last finger joint
        att.flags.writeable = False
        body._pose_attachments = att
    return att


def within_fit(body: BodyLBS, att: np.ndarray) -> np.ndarray:
    """Attachments moved up the tree into the joints the fit's kinematics covers (a finger's to
    its wrist)."""
    out = att.copy()
    for k, j in enumerate(out):
        while j >= BODY_JOINTS:
            j = body.parents[j]
        out[k] = j
    return out


def standing(wl: np.ndarray) -> bool:
    """Whether the person model's world landmarks ``wl`` [33, 3] show a person standing: each knee bent by less
    than ``STANDING_KNEE_DEG`` (a seated person's bend is 60-130 degrees on the development photos, a standing
    one's 3-27). The legs' world landmarks are the model's whole-body guess even where the legs are hidden (their
    visibility then low), and that guess still tells sitting from standing."""
    for side in ("left", "right"):
        hip, knee, ankle = (BLAZEPOSE_NAMES.index(f"{side}_{n}") for n in ("hip", "knee", "ankle"))
        thigh, shin = wl[knee] - wl[hip], wl[ankle] - wl[knee]
        cos = thigh @ shin / max(np.linalg.norm(thigh) * np.linalg.norm(shin), 1e-9)
        if np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))) >= STANDING_KNEE_DEG:
            return False
    return True


def world_bones(person: dict | None, min_visibility: float = 0.5) -> list:
    """[(joint a, joint b, unit direction [3], weight)] from the person model's world landmarks; for a person
    standing (``standing``) the torso's two bones weigh ``STANDING_TORSO_WEIGHT`` times more."""
    if not person or "world_landmarks_m" not in person:
        return []
    wl = np.asarray(person["world_landmarks_m"], np.float64)
    vis = np.asarray([r[2] for r in person["landmarks_px"]], np.float64)
    torso_k = STANDING_TORSO_WEIGHT if standing(wl) else 1.0
    out = []
    for a, b in BONES:
        ia, ib = BLAZEPOSE_NAMES.index(a), BLAZEPOSE_NAMES.index(b)
        v = min(vis[ia], vis[ib])
        d = wl[ib] - wl[ia]
        n = np.linalg.norm(d)
        if v >= min_visibility and n > 0.02:
            k = torso_k if (a, b) in TORSO_BONES else 1.0
            out.append((JOINT_NAMES.index(TO_JOINT[a]), JOINT_NAMES.index(TO_JOINT[b]), d / n, float(v) * k))
    return out


def _mirror_name(n: str) -> str:
    return n.replace("left", "<l>").replace("right", "left").replace("<l>", "right")


MIRROR = np.array([JOINT_NAMES.index(_mirror_name(n)) if _mirror_name(n) in JOINT_NAMES else k
                   for k, n in enumerate(JOINT_NAMES)])
SWAP_RATIO = 0.6  # the swapped labels must explain the network's joints this much better


def _placed_errors(uv: np.ndarray, obs: np.ndarray) -> np.ndarray:
    """Each point's distance (px) of ``uv`` [N, 2] to ``obs`` once ``uv`` is scaled and moved onto them
    (least squares, scale >= 0): the sides are judged from the body's shape, not from where the network put it
    (in the virtual camera it is often tens of pixels off, which buries the difference between the sides)."""
    a, b = uv - uv.mean(0), obs - obs.mean(0)
    scale = max(0.0, float((a * b).sum()) / max(float((a * a).sum()), 1e-12))
    return np.linalg.norm(scale * a - b, axis=1)


def _placed_error(uv: np.ndarray, obs: np.ndarray) -> float:
    """The mean of ``_placed_errors``."""
    return float(_placed_errors(uv, obs).mean())


def _confident(landmarks) -> tuple[np.ndarray, np.ndarray]:
    """The joints [K] and places [K, 2] of the landmarks of weight >= 0.5 (those the side checks and the trust
    judge by)."""
    lm = [(j, x, y) for j, x, y, w in landmarks if w >= 0.5]
    return np.array([j for j, _, _ in lm], int), np.array([[x, y] for _, x, y in lm], np.float64).reshape(-1, 2)


def _exchanged(landmarks, joints=None) -> list:
    """The landmarks with left and right exchanged in their labels: all of them, or those of ``joints``."""
    return [(int(MIRROR[j]) if joints is None or j in joints else j, x, y, w) for j, x, y, w in landmarks]


def resolve_left_right(landmarks, joints_cam, focal, principal) -> tuple[list, bool]:
    """The landmarks with their left and right exchanged where that explains the network's projected joints
    far better (error under SWAP_RATIO of the labels as given) -> (landmarks, swapped).

    A 2D person model confuses a person seen from the back with one seen from the front now and then (on
    renders and in back views): its left wrist sits on the right wrist's pixels, and a fit to it twists every
    limb through the body. Which way the person faces is what the network sees as a whole; the landmarks'
    places are kept, only their sides are taken from the network. Both labellings are compared after the
    network's joints are scaled and moved onto the landmarks (``_placed_error``): on a render where the network's
    person sat tens of pixels off, the raw errors (78.9 px as labelled, 48.4 swapped: a ratio of 0.61) hid a
    swap that the shapes show (52.0 and 21.6 px)."""
    idx, obs = _confident(landmarks)
    if (MIRROR[idx] != idx).sum() < 4:  # too few landmarks with a side
        return landmarks, False
    uv = project_points(np.asarray(joints_cam, np.float64), focal, principal)
    e, e_swapped = _placed_error(uv[idx], obs), _placed_error(uv[MIRROR[idx]], obs)
    if e_swapped >= SWAP_RATIO * e:
        return landmarks, False
    return _exchanged(landmarks), True


LIMBS = {"legs": ("knee", "ankle", "heel", "big_toe"), "arms": ("elbow", "wrist")}  # resolve_limb_sides' groups
# a pair's few landmarks are noisier than the whole body's, and the network gets one limb wrong (which leg is
# raised) far more often than the way the person faces: the exchanged pair must explain its joints 3x better
LIMB_SWAP_RATIO = 0.3


def limb_joints(limb: str) -> set[int]:
    """The 73-joint indices of a ``LIMBS`` pair, both sides."""
    return {JOINT_NAMES.index(f"{side}_{p}") for p in LIMBS[limb] for side in ("left", "right")}


def resolve_limb_sides(landmarks, joints_cam, focal, principal) -> tuple[list, list[str]]:
    """The landmarks with one limb pair's sides exchanged (the legs', the arms') where that explains the network's
    projected joints of that pair far better (their mean error under SWAP_RATIO of the labels' as given, both
    measured once the joints are scaled and moved onto all the landmarks, as ``_placed_error``) -> (landmarks,
    the pairs exchanged).

    The person model mixes up one pair of limbs on its own now and then, the rest of the body labelled right
    (a child kicking a ball, seen from the side: its left knee and foot on the right ones' pixels), which the
    whole body's check (``resolve_left_right``) cannot see: a fit to those labels crosses the legs through each
    other (on 100 renders 33 fits made PA-MPJPE 5 mm or more worse, 4 of them by 50-100 mm)."""
    idx, obs = _confident(landmarks)
    if len(idx) < 6:
        return landmarks, []
    uv = project_points(np.asarray(joints_cam, np.float64), focal, principal)
    out, swapped = list(landmarks), []
    for limb in LIMBS:  # the pairs share no joint: each is judged on the labels the others left
        group = limb_joints(limb)
        inside = np.isin(idx, list(group))
        seen = set(idx[inside].tolist())
        if not any(MIRROR[j] in seen for j in seen):  # both sides of the pair seen
            continue
        flipped = np.where(inside, MIRROR[idx], idx)
        e = _placed_errors(uv[idx], obs)[inside].mean()
        e_swapped = _placed_errors(uv[flipped], obs)[inside].mean()
        if e_swapped < LIMB_SWAP_RATIO * e:
            out, idx = _exchanged(out, group), flipped
            swapped.append(limb)
    return out, swapped


def network_pose_trust(landmarks, joints_cam, focal, principal) -> float:
    """How far the network's articulated pose can be trusted (0..1), from how well its projected joints, scaled and
    moved onto the landmarks (``_placed_errors``: where the network put the body does not count), agree with them:
    1 within TRUST_FULL of the landmarks' height, 0 from TRUST_NONE.

    Within the landmarks' own noise the network's pose holds what they hold, and its depths (which a view lacks)
    besides: bending the joints toward that noise moves limbs through depth. On 100 renders (the network in its
    own distribution) the person model's landmarks lie 4% of the person's height off the true joints (median) and
    the network's placed joints 4.2% off the landmarks (median; 2.8% p10, 8% p90); on the six development photos
    (a generic pose) 7.4% (median), none under 4.8%."""
    idx, obs = _confident(landmarks)
    if len(idx) < 6:
        return 0.0
    height = float(np.ptp(obs[:, 1]))
    if height <= 0:
        return 0.0
    uv = project_points(np.asarray(joints_cam, np.float64), focal, principal)
    e = _placed_error(uv[idx], obs) / height
    return float(np.clip((TRUST_NONE - e) / (TRUST_NONE - TRUST_FULL), 0.0, 1.0))


@dataclass
class PoseFit:
    accepted: bool
    reason: str
    error_network_px: float | None
    error_fit_px: float | None
    vertices: np.ndarray | None = None  # camera frame, when accepted
    joints: np.ndarray | None = None
    pose_change_deg: float = 0.0
    # the body's change as a whole: x -> root_rotation (x - pivot) + pivot + shift; the object,
    # placed by the network relative to the body, moves with the pelvis (``move_object``)
    root_rotation: np.ndarray | None = None
    pivot: np.ndarray | None = None
    shift: np.ndarray | None = None
    kind: str = ""  # "articulated" (joints bent) or "rigid" (the body turned and moved as a whole)
    shape_change: float = 0.0  # the largest change of a shape coefficient (0: the network's shape kept)
    terms: dict | None = None  # each term's error (px) [before, after]: landmarks_px, silhouette_px
    x: np.ndarray | None = None  # the fitted change (fit_pose's unknowns), when accepted: another fit may start there

    def move_object(self, r: np.ndarray, t: np.ndarray):
        """An object's R, T carried along with the body: moved as the pelvis moved, not turned as the body
        turned. The turn is fitted to the person model's landmarks, and the network's object is placed in the
        camera's axes, not the body's: on 100 synthetic scenes the object turned with the body lost 6 of
        the network's 30 correct ones (ADD-S), moved only it kept them (docs/SERVICE.md). The turned
        rotation stays one of the object search's hypotheses (``turned_rotation``)."""
        return np.asarray(r, np.float64), np.asarray(t, np.float64) + self.shift

    def turned_rotation(self, r: np.ndarray) -> np.ndarray:
        """An object's R turned as the body turned (a hypothesis for the object search)."""
        return self.root_rotation @ np.asarray(r, np.float64)


SIL_VERTICES = 180  # body vertices tracked for the silhouette terms
SIL_OUTLINE = 100  # points of the person mask's outline
SIL_AS_LANDMARKS = 15.0  # the silhouette's two terms weigh like this many landmarks each


@dataclass
class SilhouetteTarget:
    """The person's mask for the pose fit, occlusion-aware. ``outside``: per work pixel the distance (work
    px) to the pixels a body point may project onto (the person's, the object's: it may hide the
    person; outside the photo); ``outline``: photo px points of the person mask's outline away from the
    object's mask and the photo's border (where the body must reach); work px = (photo px - (x0, y0)) k."""

    outside: np.ndarray
    outline: np.ndarray
    x0: float
    y0: float
    k: float
    image_wh: tuple | None = None  # the photo's (w, h): a point outside it may be anywhere

    @classmethod
    def from_masks(cls, hw, ow, valid, x0: float, y0: float, k: float, image_hw=None) -> "SilhouetteTarget | None":
        import cv2

        if hw is None or hw.sum() < 50:
            return None
        outside = dist_transform_to(hw | (ow if ow is not None else False) | ~valid)
        edge = mask_boundary(hw)
        block = (ow if ow is not None else np.zeros_like(hw)) | ~valid
        near = cv2.dilate(block.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
        ys, xs = np.nonzero(edge & ~near)
        if len(xs) < 10:
            return None
        pick = np.linspace(0, len(xs) - 1, min(SIL_OUTLINE, len(xs))).astype(int)
        outline = np.stack([xs[pick] / k + x0, ys[pick] / k + y0], 1).astype(np.float64)
        wh = None if image_hw is None else (float(image_hw[1]), float(image_hw[0]))
        return cls(outside.astype(np.float64), outline, float(x0), float(y0), float(k), wh)

    def sample_outside(self, uv: np.ndarray) -> np.ndarray:
        """Photo px [..., 2] -> how far outside the allowed pixels (photo px), bilinear."""
        w = (uv - np.array([self.x0, self.y0])) * self.k
        out = sample_bilinear(self.outside, w.reshape(-1, 2)).reshape(uv.shape[:-1]) / self.k
        if self.image_wh is not None:  # beyond the photo's edge (a person cut off by it): no evidence
            off = (uv[..., 0] < 0) | (uv[..., 1] < 0) | (uv[..., 0] >= self.image_wh[0]) | (uv[..., 1] >= self.image_wh[1])
            out = np.where(off, 0.0, out)
        return out


def mean_landmark_error(uv, obs, w, min_w: float = 0.5) -> float | None:
    """Mean pixel distance of projected points ``uv`` to landmarks ``obs`` whose weight is >= ``min_w``."""
    keep = np.asarray(w) >= min_w
    if not keep.any():
        return None
    return float(np.linalg.norm(np.asarray(uv)[keep] - np.asarray(obs)[keep], axis=1).mean())


def landmark_error_px(joints_cam, landmarks, focal, principal) -> float | None:
    """The answer's joints projected with its camera against landmarks [(joint, x, y, weight)]:
    the mean distance (px) over those with weight >= 0.5."""
    if not landmarks:
        return None
    j = np.array([lm[0] for lm in landmarks])
    uv = project_points(np.asarray(joints_cam, np.float64)[j], focal, principal)
    return mean_landmark_error(uv, [lm[1:3] for lm in landmarks], [lm[3] for lm in landmarks])


def soft_l1_lm(residuals, x_start: np.ndarray, active, lo, hi, iters: int, f_scale: float = F_SCALE_PX,
               eps: float = 1e-4, jacobian=None) -> np.ndarray:
    """Levenberg-Marquardt with soft-L1 weights (IRLS) over the parameters ``active`` of ``x_start`` (the
    others held), each kept within [lo, hi] (arrays over ``active``). ``residuals(X [P, n]) -> [P, m]``
    evaluates P parameter vectors at once, so the forward-difference Jacobian is one batched call;
    ``jacobian(x [n], active) -> [m, len(active)]``, where given, is used instead. Small
    and dense (the pose fit has at most 61 unknowns): the damped normal equations are solved directly;
    stops after ``iters`` steps, when no damping up to ``LM_MAX_DAMPING`` lowers the cost, or when a step is
    under 1e-5."""
    active = np.asarray(active)
    k = len(active)
    fs = float(f_scale)

    def at(y):
        X = np.repeat(x_start[None], len(y), 0)
        X[:, active] = y
        return X

    def cost(r):
        return float((2 * fs * fs * (np.sqrt(1 + (r / fs) ** 2) - 1)).sum())

    y = x_start[active].copy()
    r = residuals(at(y[None]))[0]
    c = cost(r)
    lam = 1e-3
    for _ in range(iters):
        if jacobian is not None:
            J = jacobian(at(y[None])[0], active)
        else:
            R = residuals(at(np.concatenate([y[None], y[None] + eps * np.eye(k)])))
            J = ((R[1:] - R[0]) / eps).T
        w = 1 / np.sqrt(1 + (r / fs) ** 2)
        A = J.T @ (J * w[:, None])
        g = J.T @ (w * r)
        d_a = np.diag(A).copy() + 1e-9
        while True:
            y_new = np.clip(y - np.linalg.solve(A + lam * np.diag(d_a), g), lo, hi)
            r_new = residuals(at(y_new[None]))[0]
            c_new = cost(r_new)
            if c_new < c or lam > LM_MAX_DAMPING:
                break
            lam *= 4
        if not c_new < c:
            break
        step = np.abs(y_new - y).max()
        y, r, c, lam = y_new, r_new, c_new, max(lam / 3, 1e-7)
        if step < 1e-5:
            break
    out = x_start.copy()
    out[active] = y
    return out


class _PoseProblem:
    """The pose fit's unknowns and residuals (the module's docstring): the tracked points (landmark joints,
    bone ends and, with the person's mask, body vertices) carried rigidly by their joints, x = [a rotation
    change per fitted joint (axis-angle), a placement change, shape coefficients]."""

    def __init__(self, body, betas, pose6d, verts_cam, joints_cam, lm, focal, principal, bones, silhouette,
                 prior_scale: float = 1.0):
        self.f, self.c = np.asarray(focal, np.float64), np.asarray(principal, np.float64)
        self.pelvis = np.asarray(joints_cam[0], np.float64)
        self.body, self.silhouette = body, silhouette
        self.rot_net = rot6d_to_matrix(pose6d)
        _, self.j_rest = body.rest(betas)
        self.j0 = self.j_rest[0]
        g_rot_net, g_t_net = body.global_transforms(self.rot_net[:BODY_JOINTS], self.j_rest)
        a_net = g_t_net - np.einsum("jab,jb->ja", g_rot_net, self.j_rest[:BODY_JOINTS])
        li = np.array([j for j, _, _, _ in lm])
        self.obs = np.array([[x, y] for _, x, y, _ in lm])
        self.wts = np.array([w for _, _, _, w in lm])
        depth_bones = [(JOINT_NAMES.index(TO_JOINT[a]), JOINT_NAMES.index(TO_JOINT[b])) for a, b in BONES]
        bi = list({j for a, b, _, _ in bones for j in (a, b)}) + [j for ab in depth_bones for j in ab]
        pts = np.unique(np.concatenate([li, np.array(bi, int)])).astype(int)
        slot = {int(j): k for k, j in enumerate(pts)}
        p_rel = np.asarray(joints_cam, np.float64)[pts] - self.pelvis
        self.att = attachments(body)
        self.b_of = within_fit(body, self.att)[pts]
        self.n_joint_pts = len(pts)
        # how each tracked point and joint moves in the rest pose with the shape coefficients: skeleton
        # joints by the joint regressor, vertex keypoints by the keypoint regressor over the vertices
        nb = body.j_shapedirs.shape[-1]
        pt_dirs = body.joint_shapedirs[pts]  # [K, 3, nb]
        if silhouette is not None:  # body vertices, each carried rigidly by the joint that skins it most
            self.verts_cam = np.asarray(verts_cam, np.float64)
            self.vidx = np.linspace(0, len(self.verts_cam) - 1, SIL_VERTICES).astype(int)
            p_rel = np.concatenate([p_rel, self.verts_cam[self.vidx] - self.pelvis])
            self.b_of = np.concatenate([self.b_of, within_fit(body, np.argmax(body.lbs_weights[self.vidx], 1))])
            pt_dirs = np.concatenate([pt_dirs, body.shapedirs[self.vidx]])
        # q = R_net^T (p + j0 - a_net): each point in its joint's rest frame
        self.q = np.einsum("kba,kb->ka", g_rot_net[self.b_of], p_rel + self.j0 - a_net[self.b_of])
        self.pt_dirs_t = pt_dirs.reshape(-1, nb).T  # [nb, K*3]: a shape change's move of every point at once
        self.j_dirs_t = body.j_shapedirs[:BODY_JOINTS].reshape(-1, nb).T
        self.height = float(np.ptp(self.obs[:, 1])) or 1.0
        self.nf = nf = len(FIT_JOINTS)
        self.prior = prior_scale * np.array([PRIOR_PX_PER_RAD.get(SMPLH_JOINT_NAMES[j], LIMB_PRIOR_PX_PER_RAD)
                                             for j in FIT_JOINTS])
        self.depth_prior = prior_scale * DEPTH_PRIOR_PX
        self.sw = np.sqrt(self.wts)[:, None]
        self.lm_slots = np.array([slot[int(j)] for j in li])
        self.bones = [np.array([slot[a] for a, _, _, _ in bones], int), np.array([slot[b] for _, b, _, _ in bones], int),
                      np.array([d for _, _, d, _ in bones]).reshape(-1, 3),
                      np.sqrt(np.array([w for _, _, _, w in bones]))[:, None] if len(bones) else np.zeros((0, 1))]
        self.z0 = float(np.median(np.asarray(verts_cam)[:, 2]))
        self.dep_a = np.array([slot[a] for a, _ in depth_bones], int)
        self.dep_b = np.array([slot[b] for _, b in depth_bones], int)
        jn = np.asarray(joints_cam, np.float64)
        self.dep_net = np.array([(jn[b] - jn[a])[2] / max(np.linalg.norm(jn[b] - jn[a]), 1e-9) for a, b in depth_bones])
        self.n = 3 * nf + 3 + nb
        self.lim = np.concatenate([np.full(3 * nf, 1.2), np.full(3, 0.5), np.full(nb, SHAPE_LIMIT)])
        if silhouette is not None:
            from scipy.spatial import cKDTree

            uv0 = project_points(self.verts_cam[self.vidx], self.f, self.c)
            self.spacing = float(np.median(cKDTree(uv0).query(uv0, k=2)[0][:, 1]))  # the tracked vertices' spacing, px
            self.sil_w_in = math.sqrt(SIL_AS_LANDMARKS * float(np.mean(self.wts)) / SIL_VERTICES)
            self.sil_w_cov = math.sqrt(SIL_AS_LANDMARKS * float(np.mean(self.wts)) / len(silhouette.outline))

    def points(self, X):
        """X [P, n] -> the tracked points, camera frame [P, K, 3]."""
        P, nf, b_of = X.shape[0], self.nf, self.b_of
        rot = np.broadcast_to(self.rot_net[:BODY_JOINTS], (P, BODY_JOINTS, 3, 3)).copy()
        rot[:, FIT_JOINTS] = axis_angle_to_matrix(X[:, :3 * nf].reshape(P, nf, 3)) @ self.rot_net[FIT_JOINTS]
        db = X[:, 3 * nf + 3:]
        if np.any(db):  # the rest joints and tracked points of each shape
            jr = self.j_rest[:BODY_JOINTS] + (db @ self.j_dirs_t).reshape(P, BODY_JOINTS, 3)
            qs = self.q + (db @ self.pt_dirs_t).reshape(P, -1, 3)
            root = jr[:, None, 0]
        else:  # the network's shape: one for all
            jr, qs, root = self.j_rest[:BODY_JOINTS], self.q, self.j0
        g_rot, g_t = self.body.global_transforms(rot, jr)
        a_fit = g_t - (g_rot @ jr[..., None])[..., 0]
        p = (g_rot[:, b_of] @ qs[..., None])[..., 0] + a_fit[:, b_of] - root
        return p + X[:, None, 3 * nf:3 * nf + 3] + self.pelvis

    def residuals(self, X):
        p, nf = self.points(X), self.nf
        z = np.maximum(p[..., 2:3], 1e-3)
        uv = p[..., :2] / z * self.f + self.c
        r = [((uv[:, self.lm_slots] - self.obs) * self.sw).reshape(len(X), -1)]
        bone_a, bone_b, bone_d, bone_w = self.bones
        if len(bone_a):
            d = p[:, bone_b] - p[:, bone_a]
            d = d / np.maximum(np.linalg.norm(d, axis=-1, keepdims=True), 1e-9)
            r.append(((d - bone_d) * bone_w * WORLD_PX).reshape(len(X), -1))
        if self.depth_prior:  # the bones' depth components stay the network's unless the evidence moves them
            d = p[:, self.dep_b] - p[:, self.dep_a]
            d = d[..., 2] / np.maximum(np.linalg.norm(d, axis=-1), 1e-9)
            r.append((d - self.dep_net) * self.depth_prior)
        r.append((X[:, :3 * nf].reshape(len(X), nf, 3) * self.prior[:, None]).reshape(len(X), -1))
        r.append(X[:, 3 * nf:3 * nf + 3] * (0.05 * self.f[0] / self.z0))  # a weak pull on the placement
        r.append(X[:, 3 * nf + 3:] * SHAPE_PX_PER_UNIT)
        if self.silhouette is not None:
            r += self.sil_terms(uv[:, self.n_joint_pts:])
        return np.concatenate(r, 1)

    def sil_terms(self, uv_v):
        """[P, N, 2] projected body vertices -> the silhouette's residuals (photo px): vertices outside the
        person's (or the object's) pixels; outline points farther than the vertices' spacing from the body."""
        out = self.silhouette.sample_outside(uv_v) * self.sil_w_in
        # each outline point's nearest vertex, found for the first row (the Jacobian's rows are small steps
        # from it: the same pairs, as in ICP), then its distance on every row
        o = self.silhouette.outline
        near = np.argmin(pair_sq_dist(o, uv_v[0]), 1)
        d = np.linalg.norm(uv_v[:, near] - o[None], axis=-1)
        return [out, np.maximum(0.0, d - self.spacing) * self.sil_w_cov]

    def sil_error(self, x) -> float | None:
        """The silhouette's mean error (px): vertices outside, and outline points away from the body."""
        if self.silhouette is None:
            return None
        uv_v = project_points(self.points(x[None])[0][self.n_joint_pts:], self.f, self.c)
        a, b = self.sil_terms(uv_v[None])
        return float(a.mean() / self.sil_w_in + b.mean() / self.sil_w_cov) / 2

    def landmark_error(self, x) -> float | None:
        uv = project_points(self.points(x[None])[0][self.lm_slots], self.f, self.c)
        return mean_landmark_error(uv, self.obs, self.wts)

    def solve(self, active, x_start, iters):
        return soft_l1_lm(self.residuals, x_start, active, -self.lim[active], self.lim[active], iters,
                          jacobian=self.jacobian)

    def _point_jacobian(self, x):
        """The tracked points at x [K, 3] and their derivative with respect to the joints' rotation changes and
        the placement [K, 3, 3 nf + 3]: a change of joint j's rotation turns every point it carries about j's
        posed position, by G_parent(j) J_l(w_j) dw_j in the camera's axes."""
        nf = self.nf
        rot = self.rot_net[:BODY_JOINTS].copy()
        w = x[:3 * nf].reshape(nf, 3)
        rot[FIT_JOINTS] = axis_angle_to_matrix(w) @ self.rot_net[FIT_JOINTS]
        db = x[3 * nf + 3:]
        jr, qs = self.j_rest[:BODY_JOINTS], self.q
        if np.any(db):
            jr, qs = jr + (db @ self.j_dirs_t).reshape(BODY_JOINTS, 3), qs + (db @ self.pt_dirs_t).reshape(-1, 3)
        g_rot, g_t = self.body.global_transforms(rot, jr)
        centre = g_t - jr[0] + x[3 * nf:3 * nf + 3] + self.pelvis  # each joint's posed place, camera frame
        # the tracked points as ``points`` places them (one pose)
        p = (g_rot[self.b_of] @ (qs - jr[self.b_of])[..., None])[..., 0] + centre[self.b_of]
        fj = np.asarray(FIT_JOINTS)
        parent_rot = np.where((fj > 0)[:, None, None], g_rot[np.maximum(self._parents_of_fit, 0)], np.eye(3))
        axes = parent_rot @ left_jacobian(w)  # [nf, 3, 3]: columns = world axes
        v = p[None] - centre[fj][:, None]  # [nf, K, 3]
        a = np.broadcast_to(np.swapaxes(axes, 1, 2)[:, :, None, :], (nf, 3, len(p), 3))  # [nf, c, K, 3]
        cols = np.cross(a, v[:, None])  # A[:, c] x v = -[v]_x A[:, c]
        cols *= self.carried[:, self.b_of][:, None, :, None]
        dp = np.zeros((len(p), 3, 3 * nf + 3))
        dp[:, :, :3 * nf] = cols.transpose(2, 3, 0, 1).reshape(len(p), 3, 3 * nf)
        dp[:, :, 3 * nf:] = np.eye(3)
        return p, dp

    @cached_property
    def _parents_of_fit(self) -> np.ndarray:
        return np.array([self.body.parents[j] for j in FIT_JOINTS])

    @cached_property
    def carried(self) -> np.ndarray:
        """[nf, BODY_JOINTS] bool: which joints' frames each fitted joint carries (itself and below)."""
        par = self.body.parents
        out = np.zeros((self.nf, BODY_JOINTS), bool)
        for k, j in enumerate(FIT_JOINTS):
            for b in range(BODY_JOINTS):
                a = b
                while a > 0 and a != j:
                    a = par[a]
                out[k, b] = a == j
        return out

    def jacobian(self, x, active) -> np.ndarray:
        """d residuals / d x[active] [m, len(active)] at x: analytic for the joints' rotations and the placement
        (the points' motion through the projection, the bones' unit directions, the priors, the silhouette's
        distance map and outline pairs, as ``residuals`` pairs them), forward differences for the shape."""
        nf, n = self.nf, self.n
        p, dp = self._point_jacobian(x)
        duv = np.einsum("kab,kbc->kac", pinhole_jacobian(p, self.f[0], self.f[1]), dp)  # [K, 2, np]
        uv = project_points(p, self.f, self.c)
        rows = [(duv[self.lm_slots] * self.sw[:, :, None]).reshape(-1, duv.shape[-1])]
        bone_a, bone_b, bone_d, bone_w = self.bones

        def unit_jac(a_idx, b_idx):  # d (p_b - p_a) / |p_b - p_a| / d x
            v = p[b_idx] - p[a_idx]
            ln = np.maximum(np.linalg.norm(v, axis=-1), 1e-9)
            u = v / ln[:, None]
            proj = (np.eye(3)[None] - u[:, :, None] * u[:, None, :]) / ln[:, None, None]
            return np.einsum("kab,kbc->kac", proj, dp[b_idx] - dp[a_idx])

        if len(bone_a):
            ju = unit_jac(bone_a, bone_b)
            rows.append((ju * bone_w[:, :, None] * WORLD_PX).reshape(-1, ju.shape[-1]))
        if self.depth_prior:
            ju = unit_jac(self.dep_a, self.dep_b)
            rows.append(ju[:, 2] * self.depth_prior)
        prior = np.zeros((3 * nf + 3, dp.shape[-1]))
        prior[np.arange(3 * nf), np.arange(3 * nf)] = np.repeat(self.prior, 3)
        prior[3 * nf + np.arange(3), 3 * nf + np.arange(3)] = 0.05 * self.f[0] / self.z0
        rows.append(prior)
        nb = n - 3 * nf - 3
        rows.append(np.zeros((nb, dp.shape[-1])))  # the shape's prior: no pose column
        if self.silhouette is not None:
            sil = self.silhouette
            uv_v, duv_v = uv[self.n_joint_pts:], duv[self.n_joint_pts:]
            w_ = (uv_v - np.array([sil.x0, sil.y0])) * sil.k
            g = sample_bilinear_grad(sil.outside, w_)
            if sil.image_wh is not None:
                off = (uv_v[:, 0] < 0) | (uv_v[:, 1] < 0) | (uv_v[:, 0] >= sil.image_wh[0]) | (uv_v[:, 1] >= sil.image_wh[1])
                g = np.where(off[:, None], 0.0, g)
            rows.append(np.einsum("ka,kac->kc", g, duv_v) * self.sil_w_in)
            o = sil.outline
            near = np.argmin(pair_sq_dist(o, uv_v), 1)
            d = uv_v[near] - o
            ln = np.linalg.norm(d, axis=-1)
            gd = np.where((ln - self.spacing > 0)[:, None], d / np.maximum(ln, 1e-12)[:, None], 0.0)
            rows.append(np.einsum("ka,kac->kc", gd, duv_v[near]) * self.sil_w_cov)
        jp = np.concatenate(rows)  # [m, 3 nf + 3]
        out = np.zeros((len(jp), len(active)))
        pose_cols = [c for c in range(len(active)) if active[c] < 3 * nf + 3]
        out[:, pose_cols] = jp[:, np.asarray(active)[pose_cols]]
        shape_cols = [c for c in range(len(active)) if active[c] >= 3 * nf + 3]
        if shape_cols:
            eps = 1e-4
            X = np.repeat(x[None], len(shape_cols) + 1, 0)
            for i, c in enumerate(shape_cols):
                X[i + 1, active[c]] += eps
            R = self.residuals(X)
            out[:, shape_cols] = ((R[1:] - R[0]) / eps).T
        return out


def fit_pose(body: BodyLBS, betas, pose6d, verts_cam, joints_cam, landmarks, focal, principal, bones=(),
             silhouette_iou=None, max_nfev: int = 40, silhouette: SilhouetteTarget | None = None, start=None,
             prior_scale: float = 1.0):
    """Fit the pose to ``landmarks`` [(joint index, x px, y px, weight)]; see the module's docstring. ``silhouette``:
    the person's mask (``SilhouetteTarget``); without it, ``silhouette_iou(verts) -> IoU or None`` gates the fit.
    ``start``: another fit's ``PoseFit.x``, where the joints' fit starts (else at the rigid fit; gates as ever).
    ``prior_scale``: the pose priors' weight, times (``network_pose_trust``)."""
    lm = [(j, x, y, w) for j, x, y, w in landmarks if w > 0.3]
    if len(lm) < 6:
        return PoseFit(False, f"too few landmarks ({len(lm)} with score > 0.3; 6 needed)", None, None)
    pb = _PoseProblem(body, betas, pose6d, verts_cam, joints_cam, lm, focal, principal, bones, silhouette, prior_scale)
    nf, n, height, err = pb.nf, pb.n, pb.height, pb.landmark_error
    x0 = np.zeros(n)
    # first the body as a whole (pelvis rotation and placement: where the network's camera and the
    # photo's disagree), then every joint from there, so that limbs do not bend to fix a misplacement
    rigid = np.r_[0:3, 3 * nf:3 * nf + 3]
    x_rigid = pb.solve(rigid, x0, 15)
    x = pb.solve(np.arange(3 * nf + 3), x_rigid if start is None else np.asarray(start, float), max_nfev)
    e_net, e_rigid, e_fit = err(x0), err(x_rigid), err(x)
    if e_net is None or e_fit is None:
        return PoseFit(False, "no landmark with score >= 0.5", e_net, e_fit)
    s_net, s_rigid, s_fit = pb.sil_error(x0), pb.sil_error(x_rigid), pb.sil_error(x)
    # with the mask: the landmarks' and the silhouette's errors together (px), the landmarks not worse
    # than their noise; without it: the landmarks' alone
    total = lambda e, s_: e if s_ is None else e + s_  # noqa: E731
    better = lambda a, b: a <= GATE_RATIO * b and b - a >= GATE_HEIGHT_FRACTION * height  # noqa: E731
    kind = "articulated"
    if not better(total(e_fit, s_fit), total(e_rigid, s_rigid)):
        # bending the joints adds too little over turning and moving the body as a whole: the
        # network's articulation stays (on renders, where the network is good, the person model's
        # landmarks would otherwise bend it toward their own noise)
        x, e_fit, s_fit, kind = x_rigid, e_rigid, s_rigid, "rigid"
    change = float(np.degrees(np.linalg.norm(x[:3 * nf].reshape(nf, 3), axis=1).max()))
    terms = {"landmarks_px": [round(e_net, 2), None], "silhouette_px": [None if s_net is None else round(s_net, 2), None]}
    if not better(total(e_fit, s_fit), total(e_net, s_net)) or e_fit > e_net + GATE_HEIGHT_FRACTION * height:
        what = "landmarks" if silhouette is None else "landmarks and the person's mask"
        return PoseFit(False, f"the network's pose agrees with the {what} as well", e_net, e_fit,
                       pose_change_deg=change, terms=terms)
    shape_change = 0.0
    if kind == "articulated" and e_fit > GATE_HEIGHT_FRACTION * height:
        # then the shape with the pose (proportions: limb lengths, shoulder width, the face), where
        # the error is still above the landmarks' noise, kept only where it lowers it by a further 10%
        x_shape = pb.solve(np.arange(n), x, 10)  # with the joints and the placement
        e_shape, s_shape = err(x_shape), pb.sil_error(x_shape)
        if e_shape is not None:
            # how far it clears the gate (relative), taken in over a band: at the gate's edge the shape's fit
            # is blended in from nothing, so that float noise at the edge moves the answer a little, not by
            # the whole refit (a wider body 30 cm nearer or not)
            margin = (SHAPE_GATE_RATIO * e_fit - e_shape) / max(e_fit, 1e-9)
            if s_shape is not None:
                margin = min(margin, (s_fit / SHAPE_GATE_RATIO - s_shape) / max(s_fit, 1e-9))
            w = soft_gate(margin) * soft_gate(e_fit / (GATE_HEIGHT_FRACTION * height) - 1)
            if w > 0:
                x = x + w * (x_shape - x)
                e_fit, s_fit = (e_shape, s_shape) if w == 1 else (err(x), pb.sil_error(x))
                shape_change = float(np.abs(x[3 * nf + 3:]).max())
    terms["landmarks_px"][1] = round(e_fit, 2)
    terms["silhouette_px"][1] = None if s_fit is None else round(s_fit, 2)
    verts, joints = deform(body, betas, pb.rot_net, x, verts_cam, joints_cam, pb.att)
    if silhouette_iou is not None and silhouette is None:
        before, after = silhouette_iou(verts_cam), silhouette_iou(verts)  # the fitted one last
        if before is not None and after is not None and after < before - GATE_IOU_DROP:
            return PoseFit(False, f"the fitted pose would lower the person mask's IoU ({before:.3f} -> {after:.3f})",
                           e_net, e_fit, pose_change_deg=change, terms=terms)
    # the pelvis joint's rotation change, in the camera frame: G_fit[0] G_net[0]^T = R(w0)
    return PoseFit(True, "", e_net, e_fit, verts, joints, change, axis_angle_to_matrix(x[:3]), pb.pelvis,
                   x[3 * nf:3 * nf + 3].copy(), kind, shape_change, terms, x.copy())


def soft_gate(margin: float, band: float = SOFT_GATE_BAND) -> float:
    """-> how much of a gated fit to take (0..1), from the margin by which it clears the gate (relative to the
    gate's threshold; <= 0: not cleared): nothing at the edge, all of it ``band`` beyond. A hard gate turns float
    noise at its edge (1e-5 of the network's outputs) into the whole fit or none; this one into a little of it."""
    return float(np.clip(margin / band, 0.0, 1.0))


def deform(body: BodyLBS, betas, rot_net, x, verts_cam, joints_cam, att=None):
    """Apply the fitted change ``x`` to the network's mesh and joints (camera frame)."""
    nf = len(FIT_JOINTS)
    att = attachments(body) if att is None else att
    _, j_rest = body.rest(betas)
    j0 = j_rest[0]
    rot = rot_net.copy()
    rot[FIT_JOINTS] = axis_angle_to_matrix(x[:3 * nf].reshape(nf, 3)) @ rot_net[FIT_JOINTS]
    db = np.zeros(body.shapedirs.shape[-1]) if len(x) <= 3 * nf + 3 else x[3 * nf + 3:]
    j_fit = j_rest + body.j_shapedirs @ db  # the fitted shape's rest joints
    g_net, t_net = body.global_transforms(rot_net, j_rest)
    g_fit, t_fit = body.global_transforms(rot, j_fit)
    a_net = t_net - np.einsum("jab,jb->ja", g_net, j_rest)
    a_fit = t_fit - np.einsum("jab,jb->ja", g_fit, j_fit)
    r_rel = g_fit @ np.transpose(g_net, (0, 2, 1))  # [J,3,3]
    off = a_fit - np.einsum("jab,jb->ja", r_rel, a_net)  # per joint: y -> r_rel (y + j0) + off - j0'
    pelvis = np.asarray(joints_cam[0], np.float64)
    shift = x[3 * nf:3 * nf + 3]
    w = body.lbs_weights.astype(np.float64)
    w = w / w.sum(1, keepdims=True)  # float32 weights sum to 1 only within 1e-7: no change must move nothing
    v = np.asarray(verts_cam, np.float64) - pelvis + j0
    wr = (w @ r_rel.reshape(-1, 9)).reshape(-1, 3, 3)
    verts = np.einsum("vab,vb->va", wr, v) + w @ off
    jn = np.asarray(joints_cam, np.float64) - pelvis + j0
    joints = np.einsum("kab,kb->ka", r_rel[att], jn) + off[att]
    if np.any(db):  # the shape's change of the rest mesh, turned as the fitted pose turns each vertex
        dv = body.shapedirs @ db  # [V, 3]
        wg = (w @ g_fit.reshape(-1, 9)).reshape(-1, 3, 3)
        verts = verts + np.einsum("vab,vb->va", wg, dv)
        # each joint's rest position moves with the shape (as the fit's tracked points), turned by
        # the joint it is attached to
        dj = body.joint_shapedirs @ db
        joints = joints + np.einsum("kab,kb->ka", g_fit[att], dj[:len(att)])
    return verts - j_fit[0] + pelvis + shift, joints - j_fit[0] + pelvis + shift


def pa_mpjpe(pred: np.ndarray, gt: np.ndarray) -> float:
    """Mean joint error after the best similarity transform (Procrustes), in the inputs' units."""
    s, r, t = procrustes(pred, gt, scale=True)
    return float(np.linalg.norm(apply_similarity(pred, s, r, t) - gt, axis=1).mean())


__all__ = ["fit_pose", "deform", "world_bones", "attachments", "pa_mpjpe", "landmark_error_px", "PoseFit"]
