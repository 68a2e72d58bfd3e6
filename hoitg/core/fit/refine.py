"""Refinement after the network: the answer fitted to the evidence in the photo. Torch-free.

The network's answer is the start; the masks it was given (and the person's 2D landmarks, from the
person model or the request) are the evidence:

1. human, rigid: a translation ``d`` of the whole mesh (its depth moves it along the viewing ray and
   so scales its silhouette) that brings the projected silhouette's contour onto the person mask's
   (chamfer on distance transforms, both ways) and, with landmarks, the projected joints onto them;
   the pose stays the network's;
2. object, 6 DoF: a global search (``hoitg.core.fit.object_search``) over every rotation, placed against
   the body parts that touch the object, with the network's pose fitted locally (``fit_object``:
   every projected surface point in the object mask or where the person hides it, the mask's outline
   on the projected outline, a prior toward the network's rotation, bounded changes, the network's
   contact kept, no sinking into the moved human) as one candidate; one score picks the answer;
3. the human fits are each kept only where they raise their mesh's agreement (mask IoU); else the
   network's.

The human fits run on a 192x192 grid over the crop box (the interaction region), the object search on
grids over the object mask's box, so the cost does not depend on the photo's size. Agreement (``agreement`` in the answer) is the IoU of each projected
mesh with its mask, leaving out the pixels of the other mask, where either may hide the other.
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from enum import Enum
from functools import partial

import cv2
import numpy as np
from scipy.optimize import least_squares
from scipy.spatial import ConvexHull, cKDTree

from hoitg.core.fit import solve_terms
from hoitg.core.fit.object_search import LOCAL_STEP_SCALE
from hoitg.core.common.work_grid import (View, contour_points, depth_behind, depth_behind_jacobian, dist_to_polygon,
                                  dist_transform_to, hull_outline_terms, left_jacobian, mask_boundary, masked_iou,
                                  point_jacobian, rotation_from_vector, sample_bilinear, sample_bilinear_grad,
                                  silhouette, spread, surface_samples, vertex_normals)


class RefineMode(str, Enum):
    """A request's ``refine``: which fits run after the network (``FITS``); case and spaces are forgiven."""

    NONE = "none"
    OBJECT = "object"
    HUMAN = "human"
    POSE = "pose"
    ALL = "all"
    THOROUGH = "thorough"

    @classmethod
    def _missing_(cls, value):
        if isinstance(value, str):
            return next((m for m in cls if m.value == value.strip().lower()), None)
        return None

    @property
    def needs_landmarks(self) -> bool:
        return needs_landmarks(self.value)


MODES = tuple(m.value for m in RefineMode)
# what each mode fits: ``thorough`` is ``all`` with the object search's larger budget (batch work)
FITS = {"none": (), "object": ("object",), "human": ("human",), "pose": ("pose",),
        "all": ("human", "pose", "object", "clothes"), "thorough": ("human", "pose", "object", "clothes")}


def needs_landmarks(mode: str) -> bool:
    """Whether the mode's fits use the person's 2D landmarks (the person model runs for them)."""
    return "pose" in FITS.get(mode, ()) or "human" in FITS.get(mode, ())
CONTACT_M = 0.05
log = logging.getLogger("hoitg.refine")
LANDMARK_MARGIN = 0.04  # of the person mask's height: see landmarks_on_person
WARM_STEPS = 6  # the pose fit with the mask, started from the landmarks' fit: steps
LOW_OBJECT_AGREEMENT = 0.3  # under it, the answer warns that the object's pose is uncertain


def agreement(h_sil, o_sil, hm, om, valid) -> dict:
    """IoU of each projected mesh with its mask, leaving out the other mask's pixels."""
    return {"human_mask_iou": None if hm is None else masked_iou(h_sil, hm, om, valid),
            "object_mask_iou": None if om is None else masked_iou(o_sil, om, hm, valid)}


# ------------------------------------------------------------------ human
def fit_human(verts, faces, joints, hm, om, valid, view: View, landmarks=None, s0=None):
    """-> (d, silhouette): the translation d [3] (metres) of the human mesh that best matches the
    person mask (and the landmarks: [(joint index, x_work, y_work, weight)]), zeros where nothing
    improves, and the mesh's silhouette there. ``s0``: its silhouette as it is, when known."""
    s0 = silhouette(verts, faces, view) if s0 is None else s0
    z = max(float(np.median(verts[:, 2])), 0.05)  # bounds need z > 0 (a scene behind the camera is refused earlier)
    c = np.array([view.cx, view.cy])
    f = np.array([view.fx, view.fy])
    have_mask = hm is not None and hm.any() and s0.any()
    lm = [(j, np.array([x, y]), w) for j, x, y, w in (landmarks or []) if w > 0.3]
    if not have_mask and len(lm) < 3:
        return np.zeros(3), s0
    if have_mask:
        p_s = contour_points(s0, 300)
        dt_m = dist_transform_to(mask_boundary(hm))
        near_obj = cv2.dilate(om.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool) if om is not None else None
        p_m = contour_points(hm, 300)
        keep = valid[p_m[:, 1].astype(int), p_m[:, 0].astype(int)]
        if near_obj is not None:  # the person's contour against the object is the object's, not the person's
            keep &= ~near_obj[p_m[:, 1].astype(int), p_m[:, 0].astype(int)]
        p_m = p_m[keep]
        # points of the rendered contour where the object hides the person do not count either
        if near_obj is not None:
            p_s = p_s[~near_obj[p_s[:, 1].astype(int), p_s[:, 0].astype(int)]]
        dt_s = dist_transform_to(mask_boundary(s0))
    jz = np.array([joints[j] for j, _, _ in lm]) if lm else np.zeros((0, 3))
    if lm:  # the landmarks' places and weights, once (the same floats as per evaluation)
        lm_w = np.array([math.sqrt(w) for _, _, w in lm])[:, None]
        lm_p = np.array([p for _, p, _ in lm])
    if have_mask:
        s_rel, m_rel = p_s - c, p_m - c

    def fun(d):
        scale = z / (z + d[2])
        shift = f * d[:2] / z
        r = []
        if have_mask:
            if len(p_s):
                r.append(sample_bilinear(dt_m, c + (s_rel + shift) * scale) / math.sqrt(len(p_s)))
            if len(p_m):
                back = c + m_rel / scale - shift
                r.append(sample_bilinear(dt_s, back) * scale / math.sqrt(len(p_m)))
        if lm:
            proj = view.project(jz + d)
            r.append(((proj - lm_p) * lm_w).ravel() / math.sqrt(len(lm)) * 0.7)
        # a weak pull toward the network's placement (the object moves with the human, so depth
        # changes here do not change their interaction)
        r.append(0.05 * f[0] * d / z)
        return np.concatenate(r)

    sol = least_squares(fun, np.zeros(3), loss="soft_l1", f_scale=2.0, diff_step=1e-3, max_nfev=60,
                        bounds=([-1, -1, -0.3 * z], [1, 1, 0.3 * z]))
    d = sol.x
    s1 = silhouette(verts + d, faces, view)
    if have_mask:
        before = masked_iou(s0, hm, om, valid) or 0.0
        after = masked_iou(s1, hm, om, valid) or 0.0
        if after < before and not lm:
            return np.zeros(3), s0
    return d, s1


# ------------------------------------------------------------------ object


def _free_outline(om, occluder, valid, n: int = 100) -> np.ndarray:
    """Up to ``n`` points (pixel centres) of the object mask's outline on its convex hull, away from the
    ``occluder`` and inside the photo: where the projected object's outline must lie."""
    edge = contour_points(om, 600)
    if len(edge) >= 3:
        hull_m = cv2.convexHull(edge.astype(np.float32))[:, 0, :].astype(np.float64)
        edge = edge[dist_to_polygon(edge, hull_m) < 1.5]
    if occluder is not None and len(edge):
        near = cv2.dilate(occluder.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
        edge = edge[~near[edge[:, 1].astype(int), edge[:, 0].astype(int)]]
    if len(edge):
        edge = edge[valid[edge[:, 1].astype(int), edge[:, 0].astype(int)]]
    return spread(edge, n) + 0.5


def fit_object(r0, t0, tmpl_verts, tmpl_faces, om, occluder, valid, view: View, human_verts=None,
               human_normals=None, contact_idx=None, contact_d0=None, max_nfev: int = 20):
    """R, T of the object that best match its mask (``occluder``: pixels where the person may hide it)."""
    # the template's convex-hull corners (so the projected outline is exact) and surface samples
    try:
        corners = tmpl_verts[ConvexHull(tmpl_verts).vertices]
    except Exception:  # a flat or degenerate template
        corners = tmpl_verts[:: max(1, len(tmpl_verts) // 150)]
    corners = spread(corners, 300)
    pts = np.concatenate([surface_samples(tmpl_verts, tmpl_faces, 250), corners])
    allowed = om | (occluder if occluder is not None else False) | ~valid
    dt_allowed = dist_transform_to(allowed)
    ys, xs = np.nonzero(om & valid)
    if len(xs) == 0:
        return r0, t0
    # coverage: the mask's outline where nothing hides it (the points of its contour on its convex
    # hull, away from the person) must lie on the outline of the projected object (the convex hull
    # of its projected points): both hulls, so a silhouette neither too large nor too small wins
    m_pts = _free_outline(om, occluder, valid)
    z = max(float(t0[2]), 0.2)
    px_per_m = view.fx / z
    tree_h, near_h = None, None
    if human_verts is not None and human_normals is not None:
        # only the human near the object can be sunk into: a small tree
        centre = tmpl_verts.mean(0) @ r0.T + t0
        radius = np.linalg.norm(tmpl_verts - tmpl_verts.mean(0), axis=1).max() + 0.3
        near_h = np.nonzero(np.linalg.norm(human_verts - centre, axis=1) < radius)[0]
        tree_h = cKDTree(human_verts[near_h]) if len(near_h) else None
    contact_idx = np.asarray(contact_idx if contact_idx is not None else [], int)

    body = (human_verts, human_normals, tree_h, near_h, contact_idx, contact_d0)

    def terms(x):
        return _object_terms(x, r0, t0, pts, view, dt_allowed, m_pts, px_per_m, body)

    # Changes are bounded: rotation 10 degrees a component (with a prior toward the network's), 25 cm
    # sideways, 1% of the depth. The answer's camera is the crop's virtual one (focal 1000 px at 256,
    # several times a real camera's), where depths are stretched by the same factor: a small change
    # of apparent size would become a large change of the object's depth relative to the person,
    # which the network predicts in metres and the outline cannot tell; sideways moves are metric
    # in any camera. Restarts from other rotations (180-degree flips, 25-degree turns) were tried
    # and made the held-out rotation error worse (docs/SERVICE.md, "Refinement"): the outline of a
    # symmetric object cannot tell its look-alike poses apart, so the network's choice is kept.
    lim = np.array([0.17, 0.17, 0.17, 0.25, 0.25, 0.01 * z])
    # its first step scaled as the search's local fit's (``LOCAL_STEP_SCALE``), within these bounds
    sol = solve_terms(terms, 6, loss="soft_l1", f_scale=2.0, max_nfev=max_nfev, bounds=(-lim, lim),
                      x_scale=np.minimum(LOCAL_STEP_SCALE, lim))
    return rotation_from_vector(sol.x[:3]) @ r0, t0 + sol.x[3:]


def _object_terms(x, r0, t0, pts, view: View, dt_allowed, m_pts, px_per_m: float, body):
    """``fit_object``'s residuals at x (rotation change, translation change) and their Jacobian [R, 6] (analytic:
    ``hoitg.core.common.work_grid``'s gradients): points inside the allowed pixels, the mask's free outline on
    the projected hull, the priors toward the start, the contacts the network predicted, no point inside the
    body. ``body``: (human vertices, normals, tree over the near ones, their indices, contact vertices, their
    distances at the start)."""
    human_verts, human_normals, tree_h, near_h, contact_idx, contact_d0 = body
    t = t0 + x[3:]
    p3 = pts @ (rotation_from_vector(x[:3]) @ r0).T + t
    dp = point_jacobian(p3, t, left_jacobian(x[:3]))
    uv = view.project(p3)
    duv = np.einsum("nab,nbc->nac", view.project_jacobian(p3), dp)
    n = math.sqrt(len(uv))
    res = [sample_bilinear(dt_allowed, uv) / n]
    jac = [np.einsum("na,nac->nc", sample_bilinear_grad(dt_allowed, uv), duv) / n]
    if len(m_pts):
        v, j = hull_outline_terms(m_pts, uv, duv)
        res.append(v)
        jac.append(j)
    step = max(1, len(p3) // 300)
    p3, dp = p3[::step], dp[::step]  # contact and interpenetration: 300 points are plenty
    # prior: toward the network's rotation (of the start) and translation
    res += [3.0 * x[:3], 0.02 * px_per_m * x[3:]]
    jac.append(np.c_[3.0 * np.eye(3), np.zeros((3, 3))])
    jac.append(np.c_[np.zeros((3, 3)), 0.02 * px_per_m * np.eye(3)])
    if len(contact_idx):
        hv = human_verts[contact_idx]
        d_now, qi = cKDTree(p3).query(hv)
        k = math.sqrt(len(contact_idx))
        over = d_now - contact_d0 - 0.01
        g = (p3[qi] - hv) / np.maximum(d_now, 1e-12)[:, None]
        res.append(np.maximum(0.0, over) * px_per_m / k)
        jac.append(np.where((over > 0)[:, None], np.einsum("na,nac->nc", g, dp[qi]), 0.0) * px_per_m / k)
    if tree_h is not None:
        dist, q = tree_h.query(p3, distance_upper_bound=0.05)
        hit = np.isfinite(dist)
        qi = near_h[np.where(hit, q, 0)]
        depth = depth_behind(p3, hit, qi, human_verts, human_normals)
        k = math.sqrt(len(p3))
        res.append(depth * px_per_m / k)
        jac.append(depth_behind_jacobian(depth, qi, human_normals, dp) * px_per_m / k)
    return np.concatenate(res), np.concatenate(jac)


# ------------------------------------------------------------------ the stage
@dataclass
class Refined:
    human_translation: np.ndarray  # [3] added to every human vertex and joint
    rotation: np.ndarray
    translation: np.ndarray
    agreement: dict
    agreement_network: dict
    used: dict  # which fits were kept
    human_vertices: np.ndarray | None = None  # the posed mesh (camera frame) when the pose stage's fit was kept
    human_joints: np.ndarray | None = None
    pose: dict | None = None  # the pose stage's report
    object_fit: dict | None = None  # the object search's report
    clothes: dict | None = None  # the clothes stage's report


def refine(mode: str, human_v, human_f, joints, obj_r, obj_t, tmpl_v, tmpl_f, hm, om, crop_box, focal, principal,
           image_hw, landmarks_px=None, pose_ctx: dict | None = None, contact=None, object_name: str = "",
           object_box=None, object_front=None) -> Refined:
    """Refine one answer. hm/om: the photo-sized bool masks used (or None); landmarks_px: [(joint index, x, y,
    weight)] in photo px. The human's translation carries the object with it; the object's own fit starts from
    there. ``pose_ctx`` ({body, betas, pose6d, bones}): what the pose stage needs (``hoitg.core.fit.pose``). ``contact``:
    the touching parts (a request's), else found from the photo (``hoitg.core.fit.object_search``, with ``object_box``
    where the object's mask was cut from it). ``object_front``: the template's front (its catalog's), for the search's
    facing prior."""
    if mode not in MODES:
        raise ValueError(f"refine must be one of {'|'.join(MODES)}, not {mode!r}")
    view = View.from_answer(crop_box, focal, principal)
    valid = view.valid(image_hw)
    # a landmark outside the photo is the person model's guess of a hidden body part: not evidence
    ih, iw = image_hw
    landmarks_px = [(j, x, y, w) for j, x, y, w in (landmarks_px or []) if 0 <= x < iw and 0 <= y < ih]
    hw, ow = view.to_work(hm), view.to_work(om)
    landmarks_px = landmarks_on_person(landmarks_px, hw, ow, valid, view)
    obj_v0 = tmpl_v @ obj_r.T + obj_t
    h_sil0, o_sil0 = silhouette(human_v, human_f, view), silhouette(obj_v0, tmpl_f, view)
    before = agreement(h_sil0, o_sil0, hw, ow, valid)
    d, r, t = np.zeros(3), obj_r, obj_t
    used = {"human": False, "object": False, "pose": False, "clothes": False}
    h_sil, o_sil = h_sil0, o_sil0
    new_v, new_j, pose_report, turned = None, None, None, ()
    if "human" in FITS[mode]:
        lm = [(j, (x - view.x0) * view.k, (y - view.y0) * view.k, w) for j, x, y, w in (landmarks_px or [])]
        d, h_sil = fit_human(human_v, human_f, joints, hw, ow, valid, view, lm, s0=h_sil0)
        if np.any(d != 0):
            used["human"] = True
            t = obj_t + d
            o_sil = silhouette(tmpl_v @ r.T + t, tmpl_f, view)
    if "pose" in FITS[mode]:
        pose_report, fit, fit_sil = _pose_stage(pose_ctx, human_v + d, joints + d, landmarks_px, focal, principal,
                                                human_f, hw, ow, valid, view, h_sil, image_hw)
        if fit is not None:
            new_v, new_j = fit.vertices, fit.joints
            used["pose"] = True
            h_sil = fit_sil if fit_sil is not None else silhouette(new_v, human_f, view)
            turned, (r, t) = (fit.turned_rotation(r),), fit.move_object(r, t)  # the turned R: a hypothesis
            o_sil = silhouette(tmpl_v @ r.T + t, tmpl_f, view)
    object_report, hn = None, None
    if "object" in FITS[mode] and ow is not None and ow.any():
        from hoitg.core.fit.object_search import search_object

        hv = human_v + d if new_v is None else new_v
        jv = joints + d if new_j is None else new_j
        hn = vertex_normals(hv, human_f)  # the fits' body surface: the network candidate's and the search's
        r_loc, t_loc = _object_local(r, t, obj_v0, human_v, tmpl_v, tmpl_f, ow, hw, h_sil, o_sil, valid, view, hv, hn)
        iou_now = masked_iou(h_sil, hw, ow, valid) if hw is not None else None
        human_shift_cost = partial(_human_shift_cost, h_sil, iou_now, hw, ow, valid, view, float(np.median(hv[:, 2])))
        fit = search_object(object_name, tmpl_v, tmpl_f, r, t, om, hm, image_hw, focal, principal, hv, human_f, jv,
                            contact=contact, mode=mode, landmarks_px=landmarks_px, local=(r_loc, t_loc),
                            human_shift_cost=human_shift_cost, object_box=object_box, extra_rotations=turned, human_normals=hn,
                            front=object_front)
        if fit is not None and fit.human_shift is not None:  # the joint step moved the person out of the object
            d = d + fit.human_shift
            used["human"] = True
            if new_v is not None:
                new_v, new_j = new_v + fit.human_shift, new_j + fit.human_shift
            h_sil = silhouette(human_v + d if new_v is None else new_v, human_f, view)
        if fit is not None:
            used["object"] = not (np.array_equal(fit.rotation, r) and np.array_equal(fit.translation, t))
            r, t = fit.rotation, fit.translation
            o_sil = silhouette(tmpl_v @ r.T + t, tmpl_f, view)
            object_report = _object_report(fit)
    clothes_report = None
    if "clothes" in FITS[mode] and hw is not None and hw.any():
        hv = human_v + d if new_v is None else new_v
        clothes_report, clothed, c_sil = _clothes_stage((pose_ctx or {}).get("body"), hv, human_f, hw, ow, valid, view,
                                                       h_sil, (tmpl_v @ r.T + t, tmpl_f), hn)
        if clothed is not None:
            new_v, h_sil, used["clothes"] = clothed, c_sil, True
            new_j = joints + d if new_j is None else new_j
    return Refined(d, r, t, agreement(h_sil, o_sil, hw, ow, valid), before, used, new_v, new_j, pose_report,
                   object_report, clothes_report)


def _human_shift_cost(h_sil, iou_now, hw, ow, valid, view: View, z_h: float, dv) -> float:
    """The person's mask agreement lost by moving the person by dv (its outline ``h_sil``, whose agreement is
    ``iou_now``, shifted at depth z_h); none where there is no agreement to lose."""
    if iou_now is None:
        return 0.0
    a = np.float32([[1, 0, view.fx * dv[0] / z_h], [0, 1, view.fy * dv[1] / z_h]])
    moved = cv2.warpAffine(h_sil.astype(np.uint8), a, (view.size, view.size), flags=cv2.INTER_NEAREST) > 0
    return iou_now - (masked_iou(moved, hw, ow, valid) or 0.0)


def _clothes_stage(body, hv, faces, hw, ow, valid, view, h_sil, obj_mesh=None, normals=None):
    """-> (report, the clothed vertices or None, their silhouette or None): the body's surface moved out to the
    person's mask (``hoitg.core.fit.clothes``), pressed flat under the object (``obj_mesh``: its placed vertices
    and faces), kept where the mesh's agreement with the mask rises."""
    from hoitg.core.fit.clothes import fit_clothes, part_weights, pressed

    if body is None or len(body.lbs_weights) != len(hv):
        return {"ran": False, "reason": "the bundle's network gives no body model to clothe"}, None, None
    normals = vertex_normals(hv, faces) if normals is None else normals  # the object stage's: the same body, moved
    c = fit_clothes(hv, normals, part_weights(body), h_sil, hw, ow, valid, view)
    if not c.per_vertex_m.any():
        return {"ran": True, "accepted": False, "reason": "no margin beyond the body's outline"}, None, None
    off = c.per_vertex_m if obj_mesh is None else pressed(c.per_vertex_m, hv, normals, surface_samples(*obj_mesh, 5000))
    clothed = hv + off[:, None] * normals
    sil = silhouette(clothed, faces, view)
    before, after = masked_iou(h_sil, hw, ow, valid), masked_iou(sil, hw, ow, valid)
    ok = before is not None and after is not None and after > before
    report = {"ran": True, "accepted": bool(ok), "iou": [round(before or 0, 4), round(after or 0, 4)],
              "largest_offset_cm": round(float(c.offsets_m.max()) * 100, 2),
              "mean_offset_cm": round(float(off.mean()) * 100, 2), "votes": c.votes}
    return report, (clothed if ok else None), (sil if ok else None)


def _object_local(r, t, obj_v0, human_v, tmpl_v, tmpl_f, ow, hw, h_sil, o_sil, valid, view, hv, hn):
    """The network's object pose fitted locally (``fit_object``: bounded changes, the network's contact
    kept), kept where it raises the mask IoU: the network's candidate in the object search."""
    d0, _ = cKDTree(obj_v0).query(human_v, distance_upper_bound=CONTACT_M)
    contact = np.nonzero(np.isfinite(d0))[0]
    contact = spread(contact, 60)
    occluder = hw if hw is not None else h_sil
    r1, t1 = fit_object(r, t, tmpl_v, tmpl_f, ow, occluder, valid, view, hv, hn, contact, d0[contact], max_nfev=8)
    o_new = silhouette(tmpl_v @ r1.T + t1, tmpl_f, view)
    if (masked_iou(o_new, ow, hw, valid) or 0) > (masked_iou(o_sil, ow, hw, valid) or 0) + 0.01:
        return r1, t1
    return r, t


def _object_report(fit) -> dict:
    """The answer's ``refine.object_fit``: what the object search chose and why (its score's terms)."""
    return {"chosen": fit.source, "score": round(fit.score, 4), "trust_in_network": round(fit.trust, 3),
            "contact_parts": fit.contact_parts, "contact_source": fit.contact_source,
            "contact_cm": None if fit.contact_m is None else round(fit.contact_m * 100, 2),
            "penetration_cm": round(fit.penetration_m * 100, 2), "hypotheses": fit.hypotheses,
            "human_shift_cm": None if fit.human_shift is None else [round(float(v) * 100, 2) for v in fit.human_shift]}


def landmarks_on_person(landmarks_px, hw, ow, valid, view: View, margin: float = LANDMARK_MARGIN):
    """Landmarks weighted by how well the person's mask supports them: a joint lies inside the person
    (or behind the object, or outside the photo), so a landmark further than ``margin`` (of the mask's
    height) outside those pixels loses weight, linearly to none at twice that (the person model, run on a
    photo or a render it does not know, puts a hand or a foot on the background now and then). Without a
    person mask the landmarks are kept as they are."""
    if not landmarks_px or hw is None or not hw.any():
        return landmarks_px
    ys = np.nonzero(hw.any(1))[0]
    m = max(2.0, margin * float(ys[-1] - ys[0] + 1))
    dt = dist_transform_to(hw | (ow if ow is not None else False) | ~valid)
    out = []
    for j, x, y, w in landmarks_px:
        u = np.array([[(x - view.x0) * view.k, (y - view.y0) * view.k]])
        inside = 0 <= u[0, 0] < view.size and 0 <= u[0, 1] < view.size
        d = float(sample_bilinear(dt, u)[0]) if inside else 0.0
        out.append((j, x, y, w * float(np.clip(2.0 - d / m, 0.0, 1.0))))
    return out


def _pose_stage(ctx, verts, joints, landmarks_px, focal, principal, faces, hw, ow, valid, view, sil_now,
                image_hw=None):
    """-> (report for the answer, PoseFit or None, the fitted mesh's silhouette or None)."""
    from hoitg.core.fit.pose import (GATE_HEIGHT_FRACTION, TRUST_GAIN, SilhouetteTarget, fit_pose, limb_joints,
                                     network_pose_trust, resolve_left_right, resolve_limb_sides)

    if ctx is None or ctx.get("body") is None:
        why = (ctx or {}).get("why") or "the bundle's network gives no pose to fit"
        return {"ran": False, "reason": why}, None, None
    if not landmarks_px:
        return {"ran": False, "reason": "no landmarks (the person model found none; or send keypoints)"}, None, None
    landmarks_px, swapped = resolve_left_right(landmarks_px, joints, focal, principal)
    bones = () if swapped else ctx.get("bones", ())  # the world landmarks' depths belong to the other facing
    limbs = []
    if not swapped:  # one pair of limbs labelled the other way round: its world bones too
        landmarks_px, limbs = resolve_limb_sides(landmarks_px, joints, focal, principal)
        if limbs:
            moved = {j for limb in limbs for j in limb_joints(limb)}
            bones = tuple(b for b in bones if b[0] not in moved and b[1] not in moved)
    iou, sils = None, {}
    if hw is not None and hw.any():
        def iou(v):  # the gate's person-mask agreement; the current mesh's silhouette is known
            sil = sil_now if v is verts else silhouette(v, faces, view)
            sils["last"] = sil
            return masked_iou(sil, hw, ow, valid)
    target = SilhouetteTarget.from_masks(hw, ow, valid, view.x0, view.y0, view.k, image_hw)
    trust = network_pose_trust(landmarks_px, joints, focal, principal)
    # the three fits below differ in the silhouette and the start
    fit_from = partial(fit_pose, ctx["body"], ctx["betas"], ctx["pose6d"], verts, joints, landmarks_px, focal,
                       principal, bones, iou, prior_scale=1.0 + TRUST_GAIN * trust)
    fit = fit_from()
    if target is not None:
        # with the person's mask too; kept where the landmarks still agree with it (within their noise): a mask
        # may hold what the body is not (a bulky suit, hair, a bag), the landmarks are the joints
        ys = [y for _, _, y, w in landmarks_px if w >= 0.5]
        noise = max(3.0, GATE_HEIGHT_FRACTION * (max(ys) - min(ys))) if len(ys) >= 2 else 3.0

        def agrees(f):  # accepted, and the landmarks still agree with it within their noise
            return f.accepted and (not fit.accepted or f.error_fit_px <= fit.error_fit_px + noise)

        with_mask = fit_from(silhouette=target)
        if not agrees(with_mask) and fit.accepted:
            # the silhouette led the fit from the network's pose into another basin than the landmarks':
            # started where the landmarks put the body (a few steps), kept only where the landmarks agree with
            # it within their noise, as above: the mask refines their pose, it does not move it
            warm = fit_from(max_nfev=WARM_STEPS, silhouette=target, start=fit.x)
            if agrees(warm):
                with_mask = warm
        if agrees(with_mask):
            fit = with_mask
            sils = {}  # its silhouette is drawn again by the caller
    rnd = lambda v: None if v is None else round(float(v), 2)  # noqa: E731
    report = {"ran": True, "accepted": fit.accepted, "reason": fit.reason or None,
              "landmark_error_px": {"network": rnd(fit.error_network_px), "fitted": rnd(fit.error_fit_px)},
              "largest_joint_change_deg": rnd(fit.pose_change_deg), "kind": fit.kind or None,
              "largest_shape_change": rnd(fit.shape_change), "left_right_swapped": swapped,
              "limb_sides_swapped": limbs, "network_pose_trust": round(trust, 3),
              "terms": fit.terms}
    return report, (fit if fit.accepted else None), (sils.get("last") if fit.accepted else None)


# ------------------------------------------------------------------ requests


def landmarks_for_fit(keypoints=None, person: dict | None = None) -> list:
    """[(joint index, x, y, weight)] from the request's keypoints, else the person model's landmarks."""
    from hoitg.core.common.joints import BLAZEPOSE_NAMES, COCO17_NAMES, landmark_joint_pairs

    if keypoints is not None:
        rows, kind = keypoints
        names = COCO17_NAMES if kind == "coco17" else BLAZEPOSE_NAMES
    elif person is not None:
        rows, names = person["landmarks_px"], BLAZEPOSE_NAMES
    else:
        return []
    return [(j, rows[i][0], rows[i][1], rows[i][2]) for i, j in landmark_joint_pairs(names)]


def refine_result(result, prep, masks, mode: str, landmarks=None, person: dict | None = None, contact=None,
                  object_box=None):
    """Refine a ``hoitg.core.answer.results.Result`` in place: its meshes, R, T and joints; it gains
    ``network_object`` (the network's R, T), ``human_fit`` (``refine_translation_m``, ``pose_source``,
    ``landmark_error_px``), ``refine`` (the report), ``agreement`` (final) and ``agreement_network``.
    ``mode == "none"`` only adds the agreement."""
    tmpl_v = result.object_template_vertices
    r0, t0 = np.asarray(result.rotation, np.float64), np.asarray(result.translation, np.float64)
    joints = np.asarray(result.joints, np.float64)
    result.network_object = (r0, t0)
    w, h = prep.image_size
    ctx = None
    if "pose" in FITS[mode] and result.network_pose is not None:
        from hoitg.core.fit.pose import world_bones

        ctx = dict(vars(result.network_pose), bones=world_bones(person))
    try:
        ref = refine(mode, result.human_vertices, result.human_faces, joints, r0, t0, tmpl_v, result.object_faces,
                     masks[0], masks[1], prep.crop_box, result.camera.focal_px, result.camera.principal_px, (h, w),
                     landmarks if needs_landmarks(mode) else None, ctx, contact, result.object_name, object_box,
                     result.object_front)
    except Exception as e:  # noqa: BLE001 - a fit must never fail a request that passed validation
        log.warning("refinement failed (%s: %s); answering with the network's pose", type(e).__name__, e,
                    exc_info=True)
        result.refine = {"mode": mode, "human": False, "object": False, "pose": False, "clothes": False,
                         "error": f"{type(e).__name__}: {str(e)[:200]}"}
        result.warnings.append(
            f"the refinement failed on this input ({type(e).__name__}); the answer is the network's own pose. "
            "Please report it with the photo and masks if you can")
        return None
    _record(result, ref, mode)
    if ref.used["pose"] or ref.used["clothes"]:
        result.human_vertices, result.joints = ref.human_vertices, np.asarray(ref.human_joints, np.float64)
    elif ref.used["human"]:
        result.human_vertices = result.human_vertices + ref.human_translation
        result.joints = joints + ref.human_translation
    if ref.used["object"] or ref.used["human"] or ref.used["pose"]:  # the object moves with the human, then by its own fit
        result.rotation, result.translation = ref.rotation, ref.translation
        result.object_vertices = tmpl_v @ ref.rotation.T + ref.translation
    return ref


def _record(result, ref, mode: str) -> None:
    """What the refinement did, in the Result's report fields (and the warning of a low object agreement)."""
    result.refine = {"mode": mode, **ref.used}
    articulated = ref.used["pose"] and (ref.pose or {}).get("kind") == "articulated"
    fit = result.human_fit
    fit["pose_source"] = "landmarks" if articulated else "network"
    if ref.pose is not None:
        result.refine["pose_stage"] = ref.pose
        err = ref.pose.get("landmark_error_px")
        if err:
            fit["landmark_error_px"] = err["fitted"] if ref.used["pose"] else err["network"]
    if ref.object_fit is not None:
        result.refine["object_fit"] = ref.object_fit
    if ref.clothes is not None:
        result.refine["clothes_stage"] = ref.clothes
    fit["refine_translation_m"] = [round(float(v), 5) for v in ref.human_translation]
    rnd = lambda d: {k: (None if v is None else round(v, 4)) for k, v in d.items()}  # noqa: E731
    result.agreement, result.agreement_network = rnd(ref.agreement), rnd(ref.agreement_network)
    obj_iou = ref.agreement.get("object_mask_iou")
    if mode != "none" and obj_iou is not None and obj_iou < LOW_OBJECT_AGREEMENT:
        result.warnings.append(
            f"the object's pose is uncertain: its mesh overlaps the object's mask with IoU {obj_iou:.2f} only (the "
            "template may differ from the real object, or the mask be wrong); check the object's name and mask, "
            "send 'contact', or try refine=thorough")
