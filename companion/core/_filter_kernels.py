"""Private numba kernels of the performance filter and the backup-flow safety filter.

Call them through :mod:`companion.core.performance_filter` and
:mod:`companion.core.safety_filter`, which validate inputs. Every kernel is allocation-free
(work arrays are passed in) and also runs as plain Python under ``NUMBA_DISABLE_JIT=1``.

Performance filter (DESIGN §3.6)
--------------------------------
1. Directions, found on an index of the cloud (optionally a voxel-downsampled one, so the
   cost does not grow with the cloud's density). Take the nearest point n1 within
   ``radius + soft + max(band, D(|v_des|))`` of the body centre p and the direction u1
   towards the tapered centroid of the points around n1 at most ``cover_slack`` farther
   from p and within ~37° of it (a noise-robust surface normal). Every point q behind the
   plane through n1 orthogonal to u1, up to a slack and a tilt,
   ``(q - p)·u1 >= |n1 - p| - cover_slack - cover_tilt * lateral`` (lateral: distance of
   q - p from the u1 axis), belongs to that direction: a flat wall is one direction even
   when the grid of its points makes u1 lean a little off its normal, and a convex obstacle
   is one direction too. The nearest point not yet covered (an exact tree search that
   prunes boxes lying wholly behind a plane) starts the next direction, up to
   ``max_directions``; ties break by coordinates, so the result does not depend on the
   order of the points. Directions within 10° of opposite (a corridor's walls) are then
   made exactly opposite.
2. Constraints, one per direction j with clearance c_j = |n_j - p| - radius and approach
   a_j = v_des·u_j: outside the soft margin ``v·u_j <= max((1 - s_j)**2 a_j+, min(a_j+,
   max(approach_tol, approach_rate (c_j - soft))))`` with ``s_j = clip((soft + band - c_j) /
   band, 0, 1)`` and a+ = max(a, 0);
   optionally (a model's stopping-distance table D, scaled by band_stop_factor) the first
   term is also capped by the braking curve ``D^-1((c_j - soft) / w_j)`` (``braking_speed``):
   no faster than a speed the model can stop from before the soft margin, so a slow-braking
   model has its approach removed before its backup barrier would have to (which would also
   cancel the parallel speed, eq. 22); w_j (``band_weight``) fades this out for directions
   15-30° or more off horizontal (the ground ring of a lidar)
   ("more and more of the component towards the obstacle is removed", paper §II.D; squared
   so the approach slows smoothly, without overshoot, as it reaches the soft margin; an
   approach slower than approach_tol is left alone, so direction noise of a sampled surface
   does not throttle motion along it; nor one slower than approach_rate (c_j - soft), a glide
   that reaches the soft margin only asymptotically: the squared term alone scales with a_j,
   which shrinks as a surface being passed turns sideways, and held a vehicle at 2 m/s at a
   1.5 m corridor's mouth at 0.03 m/s); inside the soft margin
   ``v·u_j <= -min(push_gain (soft - c_j), push_max)`` (push back out).
3. The output is the Euclidean projection of v_des onto the intersection of these half-spaces
   (exact: enumerate active sets of at most three independent constraints). All directions
   are handled at once, so nothing ping-pongs between walls; a command that already satisfies
   every constraint is returned unchanged (an away-pointing command is never trapped); and
   outside the soft margin the set contains 0, so the projection never speeds up.
   If push constraints from opposite sides contradict (inside the soft margin of two facing
   obstacles), all pushes are scaled by the largest feasible common factor in [0, 1]
   (bisection; at 0 the set contains 0, so it is always feasible). Likewise when meeting them
   would need a speed above sqrt(|v_des|^2 + 3 push_max^2) (surfaces seen at a shallow angle
   all round, e.g. the ground ring under a landing vehicle: push / sin(angle) upwards).

Barrier of a rollout (eq. 9 with inter-sample tightening)
---------------------------------------------------------
Sample k stands for its box (_sample_box): the hull of it and the midpoints of its chords to
samples k - 1 and k + 1, so the boxes cover the polyline through the samples (on the
two-rate schedule, TUBE_T_AT's times). ``h_k = d(box_k) - (radius + hard_margin) - the
rollout's error bound`` (TUBE_ROLLOUT x the path flown + TUBE_CHORD x |dv| dt: RK4's error
and the true path's distance from the chords, validated against 1 ms rollouts) lower-bounds
h over the path the box stands for, and ``min_k h_k`` the continuous-time minimum of h.
The minimum is exact (equal to querying every sample) except for the stationary tail: the
last samples that fit in a box of diagonal ``tail_box`` (0 by default: exact) are bounded by one
box query, which can only lower the result, by at most that diagonal. Elsewhere a sample is
skipped only when a bound proves it cannot lower the running minimum: its chunk's bounding
box is too far (one box query per chunk of 8 samples) or the triangle inequality
``d_anchor - |p_k - p_anchor| - reach_k`` (anchor: the last queried sample; reach: of the
box) is; every query passes the
running minimum (shifted by the sample's own tightening) as ``upper_m``. Sample 0 is queried
first: the fastest part of a backup usually holds the minimum (e.g. above a floor). The commit
checks only ask whether every sample is at or above a floor (``floor_m``: the running minimum
is capped there, and the search stops at the first value found below it); λ's backup and the
least-unsafe ranking get the exact minimum.
h_b = (stop_speed - |v_T|) * stop_barrier_time: positive iff the end state is slower than
``stop_speed``; scaled to metres so that, at rest, it does not cap h_T^Ω below the λ scale.
The barrier also returns the first sample whose tightened h is below ENTER_H_M (the plan
enters the hard margin there), exactly: until it is found, a sample is skipped only if a bound
proves it at or above that level too. The ranking of a step where no plan passes uses it
(``_rank``; safety_filter, step 4): unlike h_T^Ω it does not saturate.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit

from companion.core import _index_kernels as ik
from companion.core import _model_kernels as mk

_FEAS_TOL = 1e-9
_DET_TOL = 1e-9
_BISECT_ITERS = 16
_OPPOSITE_COS = math.cos(math.radians(10.0))  # snap directions closer than 10° to opposite
_CHUNK = 8  # samples per chunk of the barrier's box pruning
_CAP_COS = 0.8  # cos of the half-angle of the cap that estimates a direction's normal
_SAME_MPS = 1e-9  # commands closer than this (sum of |component differences|) are one
_GRADED_ITERS = 2  # secant steps of the graded commit's search (each one check rollout)
_GRADED_AIM = 0.1  # the secant aims this share of the allowed decrease above the limit
_GRADED_MIN_LAMBDA = 1e-3  # smaller graded λ are not tried (the λ = 0 fallbacks follow)
# The braking limit is for the slow horizontal (tilt) loop against near-vertical surfaces.
# A lidar sees the ground below as a ring of points, each a direction ~35-40° down
# that a horizontal command "approaches": those keep the fixed band (else they lift the
# vehicle, found in the harness's 45° run). Full share up to 15° of elevation, none past 30°.
BAND_FULL_ELEV_DEG = 15.0
BAND_ZERO_ELEV_DEG = 30.0
_BAND_FULL_COS = math.cos(math.radians(BAND_FULL_ELEV_DEG))
_BAND_ZERO_COS = math.cos(math.radians(BAND_ZERO_ELEV_DEG))

# Indices of the fused step's output vector (see filter_core).
O_V_PERF = 0
O_V_B = 3
O_V_SAFE = 6
O_YAW_SAFE = 9
O_LAMBDA = 10
O_H_NOW = 11
O_D_NOW = 12
O_I_NOW = 13
O_H_T = 14
O_H_B = 15
O_H_COMMIT = 16
O_COMMIT = 17  # C_CANDIDATE, C_V_B, C_ZERO or C_ESCAPE
O_PERF_LIMITED = 18
O_N_DIRS = 19
O_H_MIN = 20
O_QUERIES = 21
O_LEAST_UNSAFE = 22  # RANK_* when no plan passed the commit check (least unsafe), else 0
O_RECOVERING = 23  # 1.0 when h(x0) < 0 and plans were judged by the recovery rule
O_ANCHOR = 24  # (3,) the point the backup holds (position-hold backups; see rollout)
O_T_ENTRY = 27  # s, when the sent command, kept, enters the hard margin (inf: not within T)
O_V_ESC = 28  # (3,) the escape, away from the nearest point (zero unless tried: _escape_velocity)
O_LAMBDA_MAX = 31  # eq. (23)'s λ of h_T^Ω; O_LAMBDA is the blend's sent (0 if none is)
OUT_DIM = 32
# The estimator tube's packed parameters (see _tightening), one float64 array.
TUBE_RHO0 = 0  # m, position-error change at a zero window
TUBE_RHO_RATE = 1  # m/s, its growth with the window
TUBE_RHO_MAX = 2  # m, its bound
TUBE_BETA = 3  # m/s, horizontal velocity-bias bound (for reference: the radii tables carry it)
TUBE_WINDOW = 4  # s, the longest stretch of a hold counted into the window
TUBE_AGE = 5  # s, the cloud's age at this step
TUBE_POINT = 6  # m, how far an indexed point may be from the surface it stands for (voxels)
TUBE_INT_BOUND = 7  # m/s^2, horizontal half-width of the initial integral at this step
TUBE_INT_BOUND_Z = 8  # m/s^2, its vertical half-width
TUBE_INT_GZ_AT = 9  # where g_z's entries begin (TUBE_INT_G + rows; make_workspace sets it)
TUBE_BIAS_AT = 10  # where r_h_vel's entries begin (TUBE_INT_G + 2 rows; make_workspace)
# The rollout's two-rate schedule (mk.rollout): steps 0 .. K_FINE - 1 are the filter's dt_s,
# later ones DT_COARSE; sample k's time t_k is tube[T_AT + k].
TUBE_K_FINE = 11
TUBE_DT_COARSE = 12  # s
TUBE_T_AT = 13  # where t_k's entries begin (TUBE_INT_G + 6 rows; make_workspace)
TUBE_ROLLOUT = 14  # m per m of path, the rollout's validated integration-error bound
TUBE_CHORD = 15  # -, the path's distance from a chord per |dv| dt of its interval (validated)
# The commit checks' floor (trajectory_barrier's floor_m): 0 asks them only "feasible or not"
# (a pass reports 0, a failure the first value found below it); inf evaluates them exactly
# (SafetyFilter's exact_h, for diagnostics and tests). The same decisions either way.
TUBE_COMMIT_FLOOR = 16
# The vertical position-error change, where it grows faster than the round rho: its rate
# (m/s) and bound (m) from TUBE_RHO0 (zero rate: the round rho covers it). The points the
# memory kept out of view carry their own age on top (with_growth in the index).
TUBE_RHO_RATE_Z = 17
TUBE_RHO_MAX_Z = 18
# How far straight up from the vehicle the space is observed (m, this step;
# companion.core.observed_space; inf: no views or the option off): the filter's climb room.
TUBE_OBSERVED_UP = 19
# From here one entry per rollout sample k: g_xy(t_k), m per m/s^2 of horizontal integral
# half-width (the peak position deviation an initial-integral error causes, both horizontal
# axes summed, companion.core.integral_tube), then as many of g_z(t_k), the vertical one's,
# then the velocity-estimate bias's cylinder (companion.core.bias_tube.bias_radii, m, the
# bounds beta_h and beta_v in them): r_h_vel(t_k), r_h_hold(t_k), r_v_vel(t_k), r_v_hold(t_k),
# its horizontal radius and vertical half-height while velocity-controlled and once the hold
# has begun; then t_k (s).
TUBE_INT_G = 20
# Commit codes (what was sent): the blend (eqs. 22-23), v_b, zero velocity, the escape (away
# from the nearest point at push_max, through the performance filter; tried last).
C_CANDIDATE = 0
C_V_B = 1
C_ZERO = 2
C_ESCAPE = 3
# When no plan passes (_rank): minima of h within this (m) tie, above the integration noise
# (one period of v_b's push gains millimetres to centimetres); so do approach speeds within
# LEAST_UNSAFE_TOL_MPS (m/s), above rounding; a complete tie keeps zero, then v_b.
LEAST_UNSAFE_TOL_M = 1e-3
LEAST_UNSAFE_TOL_MPS = 1e-3
# A plan enters the hard margin where its tightened h is first below this (m): 1 mm in, so
# that rounding does not decide (at rest under a tube growing 10 mm a sample, h reaches
# exactly 0 on a sample, and a command from rest is 1e-17 m/s faster there).
ENTER_H_M = -LEAST_UNSAFE_TOL_M
# What decided the least-unsafe choice (O_LEAST_UNSAFE; 0: a plan passed): the deepest
# criterion of _rank needed to separate the sent plan from every other ranked plan.
RANK_ENTRY = 1  # it enters the hard margin later
RANK_H_MIN = 2  # same entry sample: its minimum of h is higher
RANK_APPROACH = 3  # and that ties too: its command approaches the nearest point slower
RANK_ORDER = 4  # a complete tie: the order zero, v_b, candidate, escape
RANK_ONLY = 5  # the only plan ranked (v_b, v_perf and the escape are zero)
# Recovery rule (h(x0) < 0): a plan passes if no sample's tightened h is below that of sample
# 0 by more than this (m) and it stops (h_b >= 0). It absorbs the tightening's growth while a
# push-out accelerates from rest (the speed of the next sample enters it before the distance
# gained does).
RECOVER_TOL_M = 1e-4


# --------------------------------------------------------------------------------------------
# Performance filter
# --------------------------------------------------------------------------------------------


@njit(cache=True)
def _feasible(x0, x1, x2, dirs, b, n):
    for j in range(n):
        if dirs[j, 0] * x0 + dirs[j, 1] * x1 + dirs[j, 2] * x2 > b[j] + _FEAS_TOL:
            return False
    return True


@njit(cache=True)
def project_halfspaces(v, dirs, b, n, out):
    """Project v (3,) onto {x : dirs[j]·x <= b[j], j < n} (dirs unit rows). Returns feasible.

    Exact for n half-spaces in R^3: the projection lies on the affine set of some subset of
    at most three linearly independent constraints, so the feasible candidate of least
    distance over all such subsets is the projection. ``out`` is left at v if infeasible.
    """
    v0 = v[0]
    v1 = v[1]
    v2 = v[2]
    out[0] = v0
    out[1] = v1
    out[2] = v2
    if _feasible(v0, v1, v2, dirs, b, n):
        return True
    best = math.inf
    found = False
    # one active constraint
    for i in range(n):
        r = dirs[i, 0] * v0 + dirs[i, 1] * v1 + dirs[i, 2] * v2 - b[i]
        x0 = v0 - r * dirs[i, 0]
        x1 = v1 - r * dirs[i, 1]
        x2 = v2 - r * dirs[i, 2]
        dist = (x0 - v0) ** 2 + (x1 - v1) ** 2 + (x2 - v2) ** 2
        if dist < best and _feasible(x0, x1, x2, dirs, b, n):
            best = dist
            out[0] = x0
            out[1] = x1
            out[2] = x2
            found = True
    # two active constraints: x = v - A^T G^-1 (A v - b), G = A A^T
    for i in range(n):
        for j in range(i + 1, n):
            c = dirs[i, 0] * dirs[j, 0] + dirs[i, 1] * dirs[j, 1] + dirs[i, 2] * dirs[j, 2]
            det = 1.0 - c * c
            if det < _DET_TOL:
                continue
            ri = dirs[i, 0] * v0 + dirs[i, 1] * v1 + dirs[i, 2] * v2 - b[i]
            rj = dirs[j, 0] * v0 + dirs[j, 1] * v1 + dirs[j, 2] * v2 - b[j]
            mi = (ri - c * rj) / det
            mj = (rj - c * ri) / det
            x0 = v0 - mi * dirs[i, 0] - mj * dirs[j, 0]
            x1 = v1 - mi * dirs[i, 1] - mj * dirs[j, 1]
            x2 = v2 - mi * dirs[i, 2] - mj * dirs[j, 2]
            dist = (x0 - v0) ** 2 + (x1 - v1) ** 2 + (x2 - v2) ** 2
            if dist < best and _feasible(x0, x1, x2, dirs, b, n):
                best = dist
                out[0] = x0
                out[1] = x1
                out[2] = x2
                found = True
    # three active constraints: the vertex A x = b (Cramer's rule)
    for i in range(n):
        for j in range(i + 1, n):
            for k in range(j + 1, n):
                a00 = dirs[i, 0]
                a01 = dirs[i, 1]
                a02 = dirs[i, 2]
                a10 = dirs[j, 0]
                a11 = dirs[j, 1]
                a12 = dirs[j, 2]
                a20 = dirs[k, 0]
                a21 = dirs[k, 1]
                a22 = dirs[k, 2]
                c00 = a11 * a22 - a12 * a21
                c01 = a12 * a20 - a10 * a22
                c02 = a10 * a21 - a11 * a20
                det = a00 * c00 + a01 * c01 + a02 * c02
                if abs(det) < _DET_TOL:
                    continue
                bi = b[i]
                bj = b[j]
                bk = b[k]
                # x = A^-1 b, A^-1 = adj(A) / det
                x0 = (c00 * bi + (a02 * a21 - a01 * a22) * bj + (a01 * a12 - a02 * a11) * bk) / det
                x1 = (c01 * bi + (a00 * a22 - a02 * a20) * bj + (a02 * a10 - a00 * a12) * bk) / det
                x2 = (c02 * bi + (a01 * a20 - a00 * a21) * bj + (a00 * a11 - a01 * a10) * bk) / det
                dist = (x0 - v0) ** 2 + (x1 - v1) ** 2 + (x2 - v2) ** 2
                if dist < best and _feasible(x0, x1, x2, dirs, b, n):
                    best = dist
                    out[0] = x0
                    out[1] = x1
                    out[2] = x2
                    found = True
    return found


@njit(cache=True)
def _lex_less(pts, a, b):
    """Point a before point b in (x, y, z) order: ties in distance break the same way
    whatever order the cloud is in."""
    for c in range(3):
        if pts[a, c] != pts[b, c]:
            return pts[a, c] < pts[b, c]
    return False


@njit(cache=True)
def _point_covered(qx, qy, qz, dirs, planes, k, cover_tilt):
    """q (relative to the vehicle) lies behind one of the first k direction planes."""
    r2 = qx * qx + qy * qy + qz * qz
    for j in range(k):
        s = qx * dirs[j, 0] + qy * dirs[j, 1] + qz * dirs[j, 2]
        if s >= planes[j] - cover_tilt * math.sqrt(max(r2 - s * s, 0.0)):
            return True
    return False


@njit(cache=True)
def _box_covered(bounds, node, px, py, pz, dirs, planes, k):
    """Every point of the node's box lies behind one direction plane (the tilt-free test)."""
    for j in range(k):
        s_min = 0.0
        for c, pc in ((0, px), (1, py), (2, pz)):
            u = dirs[j, c]
            s_min += (bounds[node, c] - pc) * u if u > 0.0 else (bounds[node, 3 + c] - pc) * u
        if s_min >= planes[j]:
            return True
    return False


@njit(cache=True)
def nearest_uncovered(tree, px, py, pz, upper_m, dirs, planes, k, cover_tilt, stack):
    """Exact nearest point closer than upper_m not covered by the first k directions.

    Depth-first over the k-d tree, nearer child first; a node is pruned when its box is
    farther than the best so far or lies wholly behind a direction plane. Distance ties break
    by coordinates. Returns (dist, index) or (upper_m, -1).
    """
    points, bounds, node_start, node_end, _, _ = tree
    if points.shape[0] == 0:
        return upper_m, -1
    first_leaf = (bounds.shape[0] - 1) // 2
    best2 = upper_m * upper_m
    bi = -1
    stack[0] = 0
    top = 1
    while top > 0:
        top -= 1
        node = stack[top]
        if node_end[node] <= node_start[node]:
            continue
        if _node_gap2(bounds, node, px, py, pz) > best2:
            continue
        if _box_covered(bounds, node, px, py, pz, dirs, planes, k):
            continue
        if node >= first_leaf:
            for i in range(node_start[node], node_end[node]):
                qx = points[i, 0] - px
                qy = points[i, 1] - py
                qz = points[i, 2] - pz
                d2 = qx * qx + qy * qy + qz * qz
                if d2 > best2 or (d2 == best2 and not (bi >= 0 and _lex_less(points, i, bi))):
                    continue
                if _point_covered(qx, qy, qz, dirs, planes, k, cover_tilt):
                    continue
                best2 = d2
                bi = i
        else:
            left = 2 * node + 1
            right = left + 1
            gl = _node_gap2(bounds, left, px, py, pz)
            gr = _node_gap2(bounds, right, px, py, pz)
            if gl <= gr:
                stack[top] = right
                stack[top + 1] = left
            else:
                stack[top] = left
                stack[top + 1] = right
            top += 2
    if bi < 0:
        return upper_m, -1
    return math.sqrt(best2), bi


@njit(cache=True)
def tree_directions(
    tree, px, py, pz, reach_m, radius_m, cover_slack_m, cover_tilt, max_dirs, idx, stack,
    dirs, clear, planes,
):  # fmt: skip
    """Obstacle directions around (px, py, pz) from the index; returns how many (module doc).

    dirs[j]: unit normal estimate of direction j (tapered centroid of the points near its
    nearest point, at most cover_slack_m farther from the vehicle and within ~37° of it);
    clear[j]: exact clearance (centre distance - radius_m) of its nearest point; planes[j]:
    its covering plane offset. idx, stack: int64 scratch.
    """
    points = tree[0]
    n_dirs = 0
    while n_dirs < max_dirs:
        d, bi = nearest_uncovered(
            tree, px, py, pz, reach_m, dirs, planes, n_dirs, cover_tilt, stack
        )
        if bi < 0 or d < 1e-9:
            break  # nothing more within reach (a point at the centre: the barrier handles it)
        nx = (points[bi, 0] - px) / d
        ny = (points[bi, 1] - py) / d
        nz = (points[bi, 2] - pz) / d
        # Normal: on a sampled surface the nearest point alone leans off the normal by up to
        # half the spacing over d, and a leaning direction would turn removed approach speed
        # into sideways speed. Average the points of the cap around it instead (weights
        # tapering to 0 at the rim, so points entering or leaving it by rounding or motion do
        # not jerk the direction; at most idx's capacity, nearest first); only points within
        # _CAP_COS of it count, so another surface at the same distance does not.
        reach2 = (d + cover_slack_m) ** 2
        cap_r = math.sqrt(reach2 - d * d)
        # all points of the cap (a sphere around the nearest point), shrunk until they fit
        count = idx.shape[0] + 1
        for _ in range(30):
            count = ik.points_within(tree, points[bi, 0], points[bi, 1], points[bi, 2], cap_r, idx)
            if count <= idx.shape[0]:
                break
            cap_r *= 0.7
        count = min(count, idx.shape[0])
        cx = 0.0
        cy = 0.0
        cz = 0.0
        for m in range(count):
            q = idx[m]
            rx = points[q, 0] - px
            ry = points[q, 1] - py
            rz = points[q, 2] - pz
            r2 = rx * rx + ry * ry + rz * rz
            if r2 <= reach2 and rx * nx + ry * ny + rz * nz >= _CAP_COS * math.sqrt(r2):
                if _point_covered(rx, ry, rz, dirs, planes, n_dirs, cover_tilt):
                    continue
                w = reach2 - r2
                cx += w * rx
                cy += w * ry
                cz += w * rz
        cn = math.sqrt(cx * cx + cy * cy + cz * cz)
        if cn > 1e-12:
            nx = cx / cn
            ny = cy / cn
            nz = cz / cn
        dirs[n_dirs, 0] = nx
        dirs[n_dirs, 1] = ny
        dirs[n_dirs, 2] = nz
        clear[n_dirs] = d - radius_m
        planes[n_dirs] = d - cover_slack_m
        n_dirs += 1
    # Nearly facing directions (the two walls of a corridor) are made exactly opposite: their
    # estimated normals share a tiny common component, and two constraints on a tiny common
    # component would throttle (or reverse) the speed along the corridor.
    for i in range(n_dirs):
        for j in range(i + 1, n_dirs):
            c = dirs[i, 0] * dirs[j, 0] + dirs[i, 1] * dirs[j, 1] + dirs[i, 2] * dirs[j, 2]
            if c < -_OPPOSITE_COS:
                ax = dirs[i, 0] - dirs[j, 0]
                ay = dirs[i, 1] - dirs[j, 1]
                az = dirs[i, 2] - dirs[j, 2]
                an = math.sqrt(ax * ax + ay * ay + az * az)
                dirs[i, 0] = ax / an
                dirs[i, 1] = ay / an
                dirs[i, 2] = az / an
                dirs[j, 0] = -ax / an
                dirs[j, 1] = -ay / an
                dirs[j, 2] = -az / an
    return n_dirs


@njit(cache=True)
def band_at(speed_mps, weight, band_m, band_table, band_dv):
    """Band width (m) for an approach at speed_mps: max(band_m, weight x band_table
    interpolated at speed_mps / band_dv, held at its last entry beyond); band_m if the table
    is empty."""
    n = band_table.shape[0]
    if n == 0 or not speed_mps > 0.0 or not weight > 0.0:
        return band_m
    f = speed_mps / band_dv
    if f >= n - 1:
        w = band_table[n - 1]
    else:
        i = int(f)
        w = band_table[i] + (f - i) * (band_table[i + 1] - band_table[i])
    return max(band_m, weight * w)


@njit(cache=True)
def braking_speed(dist_m, band_table, band_dv):
    """The largest speed whose band_table entry (the scaled stopping distance, non-decreasing)
    is at most dist_m: the table inverted piecewise-linearly; inf beyond its last entry."""
    n = band_table.shape[0]
    if not dist_m > 0.0:
        return 0.0
    if dist_m >= band_table[n - 1]:
        return math.inf
    lo = 0
    hi = n - 1  # band_table[lo] <= dist_m < band_table[hi]
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if band_table[mid] <= dist_m:
            lo = mid
        else:
            hi = mid
    d_lo = band_table[lo]
    d_hi = band_table[hi]
    return band_dv * (lo + (dist_m - d_lo) / (d_hi - d_lo))


@njit(cache=True)
def band_weight(ux, uy):
    """Share of the stopping-distance band a direction gets by its elevation: 1 up to
    BAND_FULL_ELEV_DEG from horizontal, 0 beyond BAND_ZERO_ELEV_DEG, linear in cos between."""
    uh = math.sqrt(ux * ux + uy * uy)
    return min(1.0, max(0.0, (uh - _BAND_ZERO_COS) / (_BAND_FULL_COS - _BAND_ZERO_COS)))


@njit(cache=True)
def constrain_velocity(
    v, dirs, clear, n_dirs, soft_m, band_m, band_table, band_dv, bw, approach_tol,
    approach_rate, push_gain, push_max, b0, push, b, out,
):  # fmt: skip
    """Performance-filter output for v (3,) given directions; returns 1 if changed, else 0.

    See the module docstring, steps 2-3. bw[j] in [0, 1]: the share of direction j in the
    braking limit (0: the fixed band only). b0, push, b are (>= n_dirs,) scratch.
    """
    any_push = False
    for j in range(n_dirs):
        a = dirs[j, 0] * v[0] + dirs[j, 1] * v[1] + dirs[j, 2] * v[2]
        c = clear[j]
        if c >= soft_m:
            ap = max(a, 0.0)
            if band_m > 0.0:
                s = (soft_m + band_m - c) / band_m
                s = min(1.0, max(0.0, s))
            else:
                s = 0.0
            lim = (1.0 - s) * (1.0 - s) * ap
            w = bw[j]
            if band_table.shape[0] > 0 and w > 0.0:
                lim = min(lim, braking_speed((c - soft_m) / w, band_table, band_dv))
            b0[j] = max(lim, min(ap, max(approach_tol, approach_rate * (c - soft_m))))
            push[j] = 0.0
        else:
            b0[j] = 0.0
            push[j] = min(push_gain * (soft_m - c), push_max)
            if push[j] > 0.0:
                any_push = True
        b[j] = b0[j] - push[j]
    ok = project_halfspaces(v, dirs, b, n_dirs, out)
    # Pushes are scaled down, all by the same largest factor in [0, 1], when they contradict
    # (facing obstacles inside the soft margin) or when meeting them would need more than
    # push_max along each of three orthogonal directions on top of the command (surfaces seen
    # at a shallow angle all round, e.g. the ground ring of a lidar, ask for push / sin(angle)
    # across them; a near-degenerate vertex is ill-conditioned): |out|^2 <= |v|^2 + 3
    # push_max^2, which one push from one wall (|v|^2 + push^2) always meets. At factor 0 the
    # set contains 0, so the projection is feasible and never faster than v.
    cap2 = v[0] * v[0] + v[1] * v[1] + v[2] * v[2] + 3.0 * push_max * push_max
    if any_push and not (ok and out[0] ** 2 + out[1] ** 2 + out[2] ** 2 <= cap2):
        lo = 0.0
        hi = 1.0
        for _ in range(_BISECT_ITERS):
            mid = 0.5 * (lo + hi)
            for j in range(n_dirs):
                b[j] = b0[j] - mid * push[j]
            fits = project_halfspaces(v, dirs, b, n_dirs, out)
            if fits and out[0] ** 2 + out[1] ** 2 + out[2] ** 2 <= cap2:
                lo = mid
            else:
                hi = mid
        for j in range(n_dirs):
            b[j] = b0[j] - lo * push[j]
        ok = project_halfspaces(v, dirs, b, n_dirs, out)
    if not ok:
        # Cannot happen (0 is feasible once pushes are scaled to 0); fail towards stopping.
        out[0] = 0.0
        out[1] = 0.0
        out[2] = 0.0
    changed = abs(out[0] - v[0]) + abs(out[1] - v[1]) + abs(out[2] - v[2]) > 0.0
    return 1 if changed else 0


@njit(cache=True)
def _node_gap2(bounds, node, x, y, z):
    g = 0.0
    for c, v in ((0, x), (1, y), (2, z)):
        lo = bounds[node, c]
        hi = bounds[node, 3 + c]
        if v < lo:
            g += (lo - v) ** 2
        elif v > hi:
            g += (v - hi) ** 2
    return g


# --------------------------------------------------------------------------------------------
# Backup flow and barrier
# --------------------------------------------------------------------------------------------


@njit(cache=True)
def plan_rollout(x0, cmd_a, steps_a, cmd_b, steps_b, anchor, p, dt_s, n_backup, traj, tube):
    """traj[0] = x0; steps_a steps with cmd_a, steps_b with cmd_b, n_backup with the backup
    (the model's one rollout, ``_model_kernels.rollout``; anchor: see there), on the tube's
    two-rate schedule (TUBE_K_FINE steps of dt_s, then TUBE_DT_COARSE).

    Returns the number of steps taken (traj rows used = that + 1).
    """
    k_fine = int(tube[TUBE_K_FINE])
    return mk.rollout(
        x0, cmd_a, steps_a, cmd_b, steps_b, anchor, p, dt_s, n_backup, traj, k_fine,
        tube[TUBE_DT_COARSE],
    )  # fmt: skip


@njit(cache=True)
def _speed(traj, k):
    return math.sqrt(traj[k, 3] ** 2 + traj[k, 4] ** 2 + traj[k, 5] ** 2)


@njit(cache=True)
def _tightening(traj, n, clear_radius_m, tube, k_vel, ck):
    """ck[0, k] = radius + hard margin + the estimator tube's round part + the rollout's
    error bound: TUBE_ROLLOUT x the path length to the far end of sample k's box (RK4's
    error; _sample_box) + TUBE_CHORD x the larger |v_j+1 - v_j| (t_j+1 - t_j) of its two
    intervals (the true path's distance from the chords the boxes cover; |dv| dt / 8 under a
    constant acceleration); ck[1, k], ck[2, k] = the radius and half-height of its cylinder
    (the velocity bias's). Sample k's tightened h is the distance from the cylinders centred in
    its box to the cloud (``nearest_to_box_cylinder``) less ck[0, k].

    The tube (see safety_filter, "Estimator error"): the cloud lives in the estimate frame, so
    what separates the true clearance from the planned one is the change of the position
    estimate's error since a point was scanned, rho(w) = min(TUBE_RHO0 + TUBE_RHO_RATE w,
    TUBE_RHO_MAX) over the window w, plus the velocity bias's effect, a cylinder of radius
    r_h and half-height r_v (its horizontal and vertical bounds apart): r_*_vel(t_k) while
    velocity-controlled (k <= k_vel: ~ the bias integrated, t_k) and r_*_hold(t_k) once the
    hold has begun (the estimate settles bias / K_p short of the point, after the drift
    before it; companion.core.bias_tube, the envelope over the plans' switch times up to
    latency + commit steps). While velocity-controlled the window ends at the state's time
    (w = the cloud's age); under a position hold the estimate is regulated to the point, so
    the window runs on to the sample (w = age + t_k - t_{k_vel}, counted up to TUBE_WINDOW:
    later samples are checked again against newer clouds before they come; t_k: the tube's
    times). Vertically the change may grow faster (TUBE_RHO_RATE_Z, up to TUBE_RHO_MAX_Z): the
    excess over rho lengthens the cylinder. A point the memory kept out of view is older
    than the cloud's stamp by its own age a: its change over w + a is at most rho(w) +
    min(TUBE_RHO_RATE a, TUBE_RHO_MAX - TUBE_RHO0) (and so vertically), which the index adds to
    the cylinder for that point (``_index_kernels.with_growth``, set by the filter).
    TUBE_POINT adds the cloud's own quantisation (CloudSnapshot.point_error_m).
    Plus the initial integral's interval: TUBE_INT_BOUND x g_xy(t_k) (tube[TUBE_INT_G + k])
    + TUBE_INT_BOUND_Z x g_z(t_k) (tube[tube[TUBE_INT_GZ_AT] + k]), the most an integral
    error inside the box can move sample k (integral_tube, per column by the triangle
    inequality; the envelope over the plans' switch times, so one table serves every plan).
    """
    age = tube[TUBE_AGE]
    int_bound = tube[TUBE_INT_BOUND]
    int_bound_z = tube[TUBE_INT_BOUND_Z]
    gz_at = int(tube[TUBE_INT_GZ_AT])
    bias_at = int(tube[TUBE_BIAS_AT])
    rows = gz_at - TUBE_INT_G
    window = tube[TUBE_WINDOW]
    t_at = int(tube[TUBE_T_AT])
    t_vel = tube[t_at + max(0, min(k_vel, n))]
    rollout_per_m = tube[TUBE_ROLLOUT]
    chord = tube[TUBE_CHORD]
    path_m = 0.0  # along the polyline of samples, to sample k
    bend_prev = 0.0  # |dv| dt of the interval before sample k
    for k in range(n + 1):
        half_next = 0.0
        bend_next = 0.0
        if k < n:
            half_next = 0.5 * _dist(traj, k, k + 1, 0)
            bend_next = _dist(traj, k, k + 1, 3) * (tube[t_at + k + 1] - tube[t_at + k])
        w = age
        r_h = tube[bias_at + k]
        r_v = tube[bias_at + 2 * rows + k]
        if k > k_vel:
            w += min(tube[t_at + k] - t_vel, window)
            r_h = tube[bias_at + rows + k]
            r_v = tube[bias_at + 3 * rows + k]
        rho = min(tube[TUBE_RHO0] + tube[TUBE_RHO_RATE] * w, tube[TUBE_RHO_MAX])
        rho_z = min(tube[TUBE_RHO0] + tube[TUBE_RHO_RATE_Z] * w, tube[TUBE_RHO_MAX_Z])
        r_v += max(0.0, rho_z - rho)
        grow = rho + tube[TUBE_POINT] + rollout_per_m * (path_m + half_next)
        grow += chord * max(bend_prev, bend_next)
        grow += int_bound * tube[TUBE_INT_G + k] + int_bound_z * tube[gz_at + k]
        ck[0, k] = clear_radius_m + grow
        ck[1, k] = r_h
        ck[2, k] = r_v
        path_m += 2.0 * half_next
        bend_prev = bend_next


@njit(cache=True)
def _dist(traj, a, b, col):
    """|traj[a, col:col+3] - traj[b, col:col+3]| (col 0: positions, 3: velocities)."""
    return math.sqrt(
        (traj[a, col] - traj[b, col]) ** 2
        + (traj[a, col + 1] - traj[b, col + 1]) ** 2
        + (traj[a, col + 2] - traj[b, col + 2]) ** 2
    )


@njit(cache=True)
def _sample_box(traj, k, n):
    """Sample k's box: the hull of it and the midpoints of its chords to samples k - 1 and
    k + 1 (those that exist), as (lo x, y, z, hi x, y, z, the distance from sample k to the
    box's farthest corner).
    The boxes of a trajectory cover the polyline through its samples; the rollout's error
    bound (TUBE_ROLLOUT) covers the true path's distance from it."""
    lox = hix = traj[k, 0]
    loy = hiy = traj[k, 1]
    loz = hiz = traj[k, 2]
    for j in (k - 1, k + 1):
        if 0 <= j <= n:
            mx = 0.5 * (traj[k, 0] + traj[j, 0])
            my = 0.5 * (traj[k, 1] + traj[j, 1])
            mz = 0.5 * (traj[k, 2] + traj[j, 2])
            lox = min(lox, mx)
            loy = min(loy, my)
            loz = min(loz, mz)
            hix = max(hix, mx)
            hiy = max(hiy, my)
            hiz = max(hiz, mz)
    # (the corner, not the farther midpoint: the midpoints may lie along different axes)
    rx = max(traj[k, 0] - lox, hix - traj[k, 0])
    ry = max(traj[k, 1] - loy, hiy - traj[k, 1])
    rz = max(traj[k, 2] - loz, hiz - traj[k, 2])
    return lox, loy, loz, hix, hiy, hiz, math.sqrt(rx * rx + ry * ry + rz * rz)


@njit(cache=True)
def _sample_h(tree, ck, traj, k, n, bound_m):
    """(tightened h of sample k of traj[0..n] with ck's column k, its box's cylinder distance
    to the cloud, index): the box query (_sample_box) bounded by bound_m (the distance
    returned is then a lower bound, index -1)."""
    return _box_h(tree, ck, k, _sample_box(traj, k, n), bound_m)


@njit(cache=True)
def _box_h(tree, ck, k, sample_box, bound_m):
    """_sample_h for sample k's box already built (a _sample_box tuple)."""
    lox, loy, loz, hix, hiy, hiz, _ = sample_box
    d, i = ik.box_cylinder_nearest(tree, lox, loy, loz, hix, hiy, hiz, ck[1, k], ck[2, k], bound_m)
    return d - ck[0, k], d, i


@njit(cache=True)
def _grow_box(box, traj, k):
    for c in range(3):
        box[c] = min(box[c], traj[k, c])
        box[3 + c] = max(box[3 + c], traj[k, c])


@njit(cache=True)
def _grow_box_mid(box, traj, a, b):
    """box grown to the midpoint of samples a and b."""
    for c in range(3):
        m = 0.5 * (traj[a, c] + traj[b, c])
        box[c] = min(box[c], m)
        box[3 + c] = max(box[3 + c], m)


@njit(cache=True)
def trajectory_barrier(
    traj, n, tree, clear_radius_m, stop_speed_mps, hb_time_s, tube, k_vel,
    tail_box_m, upper_m, ck, box, floor_m,
):  # fmt: skip
    """h_T^Ω of traj[0..n] (eq. 9, tightened): returns (h_T, h_min, h_b, k_min, queries,
    k_enter).

    h_min is the tightened minimum of h over the samples (upper_m - clear_radius_m if no
    point is within upper_m); h_b is the end-set term; k_enter is the first sample whose
    tightened h is below ENTER_H_M (the plan enters the hard margin there), n + 1 if none. A
    non-finite sample gives -inf and k_enter = -1. ck (3, >= n + 1) and box (6,) are scratch.
    Sample k's h is the distance to the cloud from the tube cylinders centred in its box
    (_sample_box: the path between samples, half a chord either side) less its round
    tightening (_tightening); boxes of several samples are their boxes' hull grown by the
    largest cylinder among them, and the triangle-inequality bound is carried as a Euclidean
    lower bound (a cylinder's distance plus its inscribed radius min(r_h, r_v); less, at the
    next sample, the reach of its box and its circumradius sqrt(r_h^2 + r_v^2)).

    Exact except for the stationary tail: the last samples whose boxes all fit in a box of
    diagonal <= tail_box_m are bounded together by one box query, so h_min is never above the
    exact value and at most tail_box_m below it, and an entry in the tail is never found later
    than it is (exact for tail_box_m = 0). Then sample 0 is queried, then chunks of _CHUNK
    samples, in order: a chunk whose box is already too far to matter is skipped whole;
    otherwise its samples are queried one by one, each skipped if a triangle-inequality bound
    from the last queried sample proves it does not matter, and each query is bounded
    (upper_m). A sample matters if it could lower the running minimum or, until the entry is
    found, be below ENTER_H_M: the threshold is max(running minimum, ENTER_H_M) until then, so
    k_enter is exact too. Before the entry every sample is >= ENTER_H_M, so this prunes as
    much as the plain running minimum except after a tail below that.

    floor_m < inf asks only "is every sample >= floor_m?" (a check that passes there): the
    threshold is capped at floor_m, so a plan that passes costs the queries that prove it
    and reports h_min = floor_m (k_enter exact if floor_m >= ENTER_H_M); one that fails
    stops at the first sample (or tail bound) found below floor_m and reports that value
    (>= the minimum above), with k_enter = -2 (not sought). floor_m = inf: all as above.
    """
    for k in range(n + 1):
        for i in range(6):
            if not math.isfinite(traj[k, i]):
                return -math.inf, -math.inf, -math.inf, k, 0, -1
    _tightening(traj, n, clear_radius_m, tube, k_vel, ck)
    grow_h = tree[5][0, 0]  # the largest cylinder growth of a point (index's with_growth)
    grow_v = tree[5][0, 1]
    h_b = (stop_speed_mps - _speed(traj, n)) * hb_time_s
    check = floor_m < math.inf  # "feasible or not": stop at the first value below floor_m
    best = math.inf  # running minimum of the (lower bounds of) h_k
    k_min = -1
    k_enter = n + 1  # not (yet) found: every sample so far is >= ENTER_H_M
    level = ENTER_H_M  # the entry level while it is sought, then -inf
    queries = 0

    # 1. The stationary tail, as one box: the samples' boxes from k_tail on are inside the
    # hull of those samples and the midpoint towards k_tail - 1.
    for c in range(3):
        box[c] = traj[n, c]
        box[3 + c] = traj[n, c]
    c_tail = ck[0, n]
    rh_tail = ck[1, n]
    rv_tail = ck[2, n]
    k_tail = n
    k = n - 1
    while k >= 0:
        diag2 = 0.0
        for c in range(3):
            # (sample 0's box adds the midpoint towards sample 1, already inside the hull)
            m = traj[k, c] if k == 0 else 0.5 * (traj[k, c] + traj[k - 1, c])
            lo = min(box[c], traj[k, c], m)
            hi = max(box[3 + c], traj[k, c], m)
            diag2 += (hi - lo) ** 2
        if diag2 > tail_box_m * tail_box_m:
            break
        # One sample must have the tail's largest tightening and cylinder both (it is
        # dominated, or dominates): then the box's bound is that sample's, and exact for a
        # one-point box; the tables' running peaks make this the usual case.
        below = ck[0, k] <= c_tail and ck[1, k] <= rh_tail and ck[2, k] <= rv_tail
        above = ck[0, k] >= c_tail and ck[1, k] >= rh_tail and ck[2, k] >= rv_tail
        if not (below or above):
            break
        _grow_box(box, traj, k)
        c_tail = max(c_tail, ck[0, k])
        rh_tail = max(rh_tail, ck[1, k])
        rv_tail = max(rv_tail, ck[2, k])
        k_tail = k
        k -= 1
    if k_tail > 0:
        _grow_box_mid(box, traj, k_tail, k_tail - 1)
    d, i = ik.box_cylinder_nearest(
        tree, box[0], box[1], box[2], box[3], box[4], box[5], rh_tail, rv_tail,
        min(upper_m, floor_m + c_tail),
    )  # fmt: skip
    queries += 1
    d_tail = d  # a lower bound of every tail sample's distance (exact if i >= 0)
    tail_found = i >= 0  # else every tail sample is >= floor_m (or beyond upper_m)
    if i >= 0:
        best = d - c_tail
        k_min = k_tail
        if check and best < floor_m:
            return min(best, h_b), best, h_b, k_min, queries, -2

    # 2. Sample 0 (the fastest part of a backup usually sets the minimum above a floor).
    ax = traj[0, 0]
    ay = traj[0, 1]
    az = traj[0, 2]
    a_d = -math.inf  # a lower bound of the Euclidean distance from (ax, ay, az) to the cloud
    if k_tail > 0:
        bound = min(min(max(best, level), floor_m) + ck[0, 0], upper_m)
        h, d, i = _sample_h(tree, ck, traj, 0, n, bound)
        queries += 1
        a_d = d + min(ck[1, 0], ck[2, 0])  # the cylinder holds the ball of its smaller extent
        if i >= 0:
            if h < ENTER_H_M:
                k_enter = 0
                level = -math.inf
            if h < best:
                best = h
                k_min = 0
                if check and best < floor_m:
                    return min(best, h_b), best, h_b, k_min, queries, -2

    # 3. The rest, chunk by chunk.
    start = 1
    while start < k_tail:
        end = min(start + _CHUNK, k_tail)
        c_max = 0.0
        rh_max = 0.0
        rv_max = 0.0
        for c in range(3):
            box[c] = traj[start, c]
            box[3 + c] = traj[start, c]
        for k in range(start, end):
            c_max = max(c_max, ck[0, k])
            rh_max = max(rh_max, ck[1, k])
            rv_max = max(rv_max, ck[2, k])
            _grow_box(box, traj, k)
        _grow_box_mid(box, traj, start, start - 1)
        _grow_box_mid(box, traj, end - 1, min(end, n))
        box_d = -math.inf  # a lower bound of every chunk sample's cylinder distance
        if min(best, floor_m) < math.inf:
            bound = min(min(max(best, level), floor_m) + c_max, upper_m)
            d, i = ik.box_cylinder_nearest(
                tree, box[0], box[1], box[2], box[3], box[4], box[5], rh_max, rv_max, bound
            )
            queries += 1
            if i < 0:
                start = end
                continue  # every sample of the chunk is at least max(best, level) + c_max away
            box_d = d
        for k in range(start, end):
            bound = min(min(max(best, level), floor_m) + ck[0, k], upper_m)
            if box_d >= bound:
                continue
            x = traj[k, 0]
            y = traj[k, 1]
            z = traj[k, 2]
            sample_box = _sample_box(traj, k, n)
            lb = a_d - math.sqrt((x - ax) ** 2 + (y - ay) ** 2 + (z - az) ** 2) - sample_box[6]
            # the cylinder's farthest point from its centre is sqrt(r_h^2 + r_v^2) away (with
            # the largest growth a point of the cloud adds to it)
            if lb - math.hypot(ck[1, k] + grow_h, ck[2, k] + grow_v) >= bound:
                continue
            h, d, i = _box_h(tree, ck, k, sample_box, bound)
            queries += 1
            ax = x
            ay = y
            az = z
            # exact, or from == bound (a lower bound) when nothing is closer; for the sample
            # itself, which its box holds
            a_d = d + min(ck[1, k], ck[2, k])
            if i >= 0:
                if k_enter > n and h < ENTER_H_M:
                    k_enter = k
                    level = -math.inf
                if h < best:
                    best = h
                    k_min = k
                    if check and best < floor_m:
                        return min(best, h_b), best, h_b, k_min, queries, -2
        start = end
    # 4. An entry in the tail: the first tail sample whose bound (the box's distance less its
    # own tightening) is below ENTER_H_M, its own box and cylinder asked where that bound is
    # not already it up to the box (a smaller cylinder than the tail's largest; exact for a
    # one-sample tail).
    k = k_tail
    while tail_found and k_enter > n and k <= n:
        if d_tail - ck[0, k] < ENTER_H_M:
            if ck[1, k] == rh_tail and ck[2, k] == rv_tail:
                k_enter = k
            else:
                h, _, _ = _sample_h(tree, ck, traj, k, n, upper_m)
                queries += 1
                if h < ENTER_H_M:
                    k_enter = k
        k += 1
    if best == math.inf:
        best = upper_m - clear_radius_m
    best = min(best, floor_m)
    return min(best, h_b), best, h_b, k_min, queries, k_enter


@njit(cache=True)
def plan_barrier(
    x0, cmd_a, steps_a, cmd_b, steps_b, n_backup, k_vel_rank, floor_m, judge_stop, tree, traj,
    cfg, ws,
):  # fmt: skip
    """Roll out a plan (cmd_a for steps_a, cmd_b for steps_b, then the backup for n_backup)
    into traj and return its trajectory_barrier tuple (cfg: StepConfig, ws: Workspace).

    k_vel_rank >= 0: the estimator tube counts the plan velocity-controlled for that many
    steps (the ranking judges every plan with one tube); -1: the plan's own. floor_m: see
    trajectory_barrier (the commit checks pass tube[TUBE_COMMIT_FLOOR]). judge_stop: h_b
    checks the stop at T (cfg.stop_speed_mps, cfg.hb_time_s); False: h_b is not judged (the
    ranking's kept plans)."""
    anchor = ws.anchor
    tube = ws.tube
    p = cfg.p
    n = plan_rollout(
        x0, cmd_a, steps_a, cmd_b, steps_b, anchor, p, cfg.dt_s, n_backup, traj, tube
    )  # fmt: skip
    # Velocity-controlled steps: all of them under a zero-velocity backup; up to the hold
    # otherwise (none if a hold is under way and no new candidate follows it).
    k_vel = n
    if p[mk.P_BACKUP_HOLD] > 0.5:
        k_vel = steps_a + steps_b
        if anchor[3] > 0.5 and steps_b == 0:
            k_vel = 0
    if k_vel_rank >= 0:
        k_vel = min(k_vel_rank, n)
    ws.last[0] = n
    ws.last[1] = k_vel
    ws.last[2] = 1 if judge_stop else 0
    return _judge(traj, n, k_vel, judge_stop, floor_m, tree, cfg, ws)


@njit(cache=True, inline="always")
def _judge(traj, n, k_vel, judge_stop, floor_m, tree, cfg, ws):
    """trajectory_barrier of a rolled-out plan (plan_barrier)."""
    stop_speed_mps = cfg.stop_speed_mps if judge_stop else 0.0
    hb_time_s = cfg.hb_time_s if judge_stop else 0.0
    return trajectory_barrier(
        traj, n, tree, cfg.radius_m + cfg.hard_m, stop_speed_mps, hb_time_s, ws.tube, k_vel,
        cfg.tail_box_m, cfg.upper_m, ws.ck, ws.box, floor_m,
    )  # fmt: skip


@njit(cache=True)
def _judge_again(floor_m, tree, cfg, ws):
    """The last plan rolled into ws.traj[0] judged again (at another floor, e.g. exactly
    after its check failed) without rolling it out again."""
    return _judge(
        ws.traj[0], ws.last[0], ws.last[1], ws.last[2] == 1, floor_m, tree, cfg, ws
    )  # fmt: skip


@njit(cache=True, inline="always")
def _commit_plan(x0, prev_cmd, cmd, floor_m, tree, cfg, ws):
    """plan_barrier of the commit check of cmd: prev_cmd for the latency (still in flight),
    cmd for the commit hold, then the backup, in ws.traj[0], with the plan's own tube and
    the stop judged at T."""
    return plan_barrier(
        x0, prev_cmd, cfg.lat_steps, cmd, cfg.per_steps, cfg.n_backup, -1, floor_m, True,
        tree, ws.traj[0], cfg, ws,
    )  # fmt: skip


@njit(cache=True, inline="always")
def _constrain(v, n_dirs, out_v, cfg, ws):
    """constrain_velocity of v into out_v against the step's n_dirs directions in ws (their
    braking-limit shares in ws.planes); returns its "limited" flag."""
    return constrain_velocity(
        v, ws.dirs, ws.clear, n_dirs, cfg.soft_m, cfg.band_m, cfg.band_table, cfg.band_dv,
        ws.planes, cfg.approach_tol, cfg.approach_rate, cfg.push_gain, cfg.push_max, ws.b0,
        ws.push, ws.bvec, out_v,
    )  # fmt: skip


@njit(cache=True)
def _blend(lam, v_hi, v_b, yaw_des, n_dirs, directional, cmd, ws):
    """The candidate of blend factor lam between v_b and v_hi into cmd (yaw rate lam yaw_des).

    directional: v_b + the projection of w = v_hi - v_b onto {w' : w'·u_j <= lam max(w·u_j,
    0), j < n_dirs} (the blend's directions u_j, ws.gdirs: _blend_directions): (1 - lam) of
    w's approach towards
    each direction is removed and its motion along them is kept. One projection onto all the
    half-spaces at once, so corners and facing walls do not ping-pong; the set holds 0 (the
    bounds are >= 0), so it is never empty, and at lam = 1 it holds w (v_hi is sent). Else
    eq. (22): lam v_hi + (1 - lam) v_b."""
    cmd[3] = lam * yaw_des
    if not directional or lam >= 1.0:
        for i in range(3):
            cmd[i] = lam * v_hi[i] + (1.0 - lam) * v_b[i]
        return
    w = ws.wv
    for i in range(3):
        w[i] = v_hi[i] - v_b[i]
    dirs = ws.gdirs
    gb = ws.gb
    for j in range(n_dirs):
        a = dirs[j, 0] * w[0] + dirs[j, 1] * w[1] + dirs[j, 2] * w[2]
        gb[j] = lam * max(a, 0.0)
    if not project_halfspaces(w, dirs, gb, n_dirs, cmd[0:3]):
        for i in range(3):  # cannot happen (0 is feasible); eq. (22) then
            cmd[i] = lam * w[i]
    for i in range(3):
        cmd[i] += v_b[i]


@njit(cache=True)
def _graded_search(x0, prev_cmd, lam, h_lam, h0, target, v_hi, v_b, yaw_des, n_dirs,
                   directional, tree, cfg, ws):  # fmt: skip
    """The graded commit's search below lam (_blend's family from v_b to v_hi), whose
    candidate's plan has the exact h_T^Ω h_lam < target: (λ found or -1, its plan's h_T^Ω,
    queries, the largest λ judged whose plan is safe (exact h_T^Ω >= 0) or -1, that h_T^Ω).
    At most _GRADED_ITERS secant steps on h_T^Ω(λ) between (0, h0) (h0: the plan under
    way's, which λ = 0 approximates) and the last λ judged, each aiming _GRADED_AIM of
    (h0 - target) above the limit, judged with one check rollout (and again exactly where
    it fails, for the next secant). A λ found leaves its candidate in ws.cmd."""
    cmd = ws.cmd
    lam_hi = lam
    h_hi = h_lam
    queries = 0
    safe_lam = -1.0
    safe_h = -math.inf
    floor_c = target if ws.tube[TUBE_COMMIT_FLOOR] < math.inf else math.inf
    aim = target + _GRADED_AIM * (h0 - target)
    for _ in range(_GRADED_ITERS):
        if not h0 - h_hi > 1e-9 or not h0 > aim:
            break
        lam_s = lam_hi * min((h0 - aim) / (h0 - h_hi), 0.95)
        if not lam_s >= _GRADED_MIN_LAMBDA:
            break
        _blend(lam_s, v_hi, v_b, yaw_des, n_dirs, directional, cmd, ws)
        h_s, _, _, _, q, _ = _commit_plan(x0, prev_cmd, cmd, floor_c, tree, cfg, ws)
        queries += q
        if h_s >= target:
            return lam_s, h_s, queries, safe_lam, safe_h
        if floor_c < math.inf:
            h_s, _, _, _, q, _ = _judge_again(math.inf, tree, cfg, ws)
            queries += q
        if safe_lam < 0.0 and h_s >= 0.0:
            safe_lam = lam_s
            safe_h = h_s
        lam_hi = lam_s
        h_hi = h_s
    return -1.0, -math.inf, queries, safe_lam, safe_h


@njit(cache=True)
def _blend_directions(n_dirs, ws):
    """ws.gdirs[:n_dirs]: the step's directions (ws.dirs) as the blend uses them, each
    snapped to horizontal if within 45° of it, else to vertical: a wall's approach is then
    removed without adding a climb or a descent (a lidar ring's nearest point on a wall is
    seldom level with the vehicle), a floor's without adding sideways motion."""
    for j in range(n_dirs):
        _snap_into(ws.dirs[j, 0], ws.dirs[j, 1], ws.dirs[j, 2], ws.gdirs, j)


@njit(cache=True)
def _snap_into(ux, uy, uz, dirs, j):
    uh = math.sqrt(ux * ux + uy * uy)
    if uh >= abs(uz):
        dirs[j, 0] = ux / uh
        dirs[j, 1] = uy / uh
        dirs[j, 2] = 0.0
    else:
        dirs[j, 0] = 0.0
        dirs[j, 1] = 0.0
        dirs[j, 2] = 1.0 if uz > 0.0 else -1.0


@njit(cache=True)
def _binding_direction(tree, x0, k_min, n_dirs, cfg, ws):
    """Add to the blend's directions (ws.gdirs, after its n_dirs) the direction in which the
    plan in ws.traj[0] is bound, as _add_direction does: from its sample k_min to that
    sample's nearest point (the obstacle's normal there) while the sample's body is clear
    of it, else (a plan through the obstacle, where that direction means nothing) from x0
    to that point. Returns the new count."""
    if k_min < 0:
        return n_dirs
    traj = ws.traj[0]
    sx = traj[k_min, 0]
    sy = traj[k_min, 1]
    sz = traj[k_min, 2]
    _, i = ik.nearest_to_point(tree, sx, sy, sz, math.inf)
    if i < 0:
        return n_dirs
    pts = tree[0]
    d2 = (pts[i, 0] - sx) ** 2 + (pts[i, 1] - sy) ** 2 + (pts[i, 2] - sz) ** 2
    if d2 > cfg.radius_m * cfg.radius_m:
        return _add_direction(sx, sy, sz, tree, i, n_dirs, ws)
    return _add_direction(x0[0], x0[1], x0[2], tree, i, n_dirs, ws)


@njit(cache=True)
def _add_direction(px, py, pz, tree, i, n_dirs, ws):
    """Add the direction from (px, py, pz) to the point i (if any) to ws.gdirs after its
    n_dirs, snapped as _blend_directions does, unless within ~10° of one already there.
    Returns the new count."""
    if i < 0:
        return n_dirs
    pts = tree[0]
    dx = pts[i, 0] - px
    dy = pts[i, 1] - py
    dz = pts[i, 2] - pz
    if dx * dx + dy * dy + dz * dz <= 1e-18:
        return n_dirs
    dirs = ws.gdirs
    _snap_into(dx, dy, dz, dirs, n_dirs)
    for j in range(n_dirs):
        c = dirs[j, 0] * dirs[n_dirs, 0] + dirs[j, 1] * dirs[n_dirs, 1]
        c += dirs[j, 2] * dirs[n_dirs, 2]
        if c > _OPPOSITE_COS:
            return n_dirs
    return n_dirs + 1


@njit(cache=True)
def _graded_commit(x0, prev_cmd, lam, h_t, target, v_perf, v_b, yaw_des, n_dirs, tree, cfg,
                   ws):  # fmt: skip
    """The graded commit (filter_core) once eq. (23)'s blend (in ws.cmd) has failed its
    target: (h_T^Ω of the candidate chosen, its λ, queries); h_T^Ω = -inf if none, else the
    candidate is in ws.cmd.

    In order, the first whose plan keeps h_T^Ω >= target: the blend again with the direction
    its plan is bound in (directional), a smaller λ (_graded_search), λ = 0 (the motion along
    the obstacles only: directional), that motion scaled towards v_b (eq. 22's family on it).
    Else the largest-λ candidate judged whose plan is safe (h_T^Ω >= 0; the plain rule),
    else none (filter_core then judges v_b, zero and the escape)."""
    cmd = ws.cmd
    directional = cfg.directional
    h_k, _, _, k_bind, queries, _ = _judge_again(math.inf, tree, cfg, ws)
    n_g = n_dirs
    if directional:
        # the nearest point's direction (a wall's normal; the performance filter's
        # directions reach only the band) and the binding one
        n_g = _add_direction(x0[0], x0[1], x0[2], tree, int(ws.out[O_I_NOW]), n_dirs, ws)
        n_g = _binding_direction(tree, x0, k_bind, n_g, cfg, ws)
        queries += 1
        if n_g > n_dirs:
            _blend(lam, v_perf, v_b, yaw_des, n_g, True, cmd, ws)
            h_k, _, _, _, q, _ = _commit_plan(x0, prev_cmd, cmd, math.inf, tree, cfg, ws)
            queries += q
    if h_k >= target:
        return h_k, lam, queries
    # the fallback: (λ, kind: 0 the blend, 1 the motion along scaled, h_T^Ω), safe plans only
    best_lam = -1.0
    best_kind = 0
    best_h = -math.inf
    if h_k >= 0.0:
        best_lam = lam
        best_h = h_k
    lam_g, h_g, q, safe_lam, safe_h = _graded_search(
        x0, prev_cmd, lam, h_k, h_t, target, v_perf, v_b, yaw_des, n_g, directional, tree,
        cfg, ws,
    )  # fmt: skip
    queries += q
    if lam_g > 0.0:
        return h_g, lam_g, queries
    if best_lam < 0.0 and safe_lam > 0.0:
        best_lam = safe_lam
        best_h = safe_h
    v_along = ws.va
    if directional:
        _blend(0.0, v_perf, v_b, yaw_des, n_g, True, cmd, ws)
        for i in range(3):
            v_along[i] = cmd[i]
        if abs(cmd[0] - v_b[0]) + abs(cmd[1] - v_b[1]) + abs(cmd[2] - v_b[2]) > _SAME_MPS:
            h_a, _, _, _, q, _ = _commit_plan(x0, prev_cmd, cmd, math.inf, tree, cfg, ws)
            queries += q
            if h_a >= target:
                return h_a, 0.0, queries
            s_g, h_g, q, safe_s, safe_h = _graded_search(
                x0, prev_cmd, 1.0, h_a, h_t, target, v_along, v_b, 0.0, 0, False, tree, cfg,
                ws,
            )  # fmt: skip
            queries += q
            if s_g > 0.0:
                return h_g, 0.0, queries
            if best_lam < 0.0 and h_a >= 0.0:
                best_lam = 0.0
                best_h = h_a
            elif best_lam < 0.0 and safe_s > 0.0:
                best_lam = safe_s
                best_kind = 1
                best_h = safe_h
    if best_lam < 0.0:
        return -math.inf, 0.0, queries
    if best_kind == 1:
        _blend(best_lam, v_along, v_b, 0.0, 0, False, cmd, ws)
        return best_h, 0.0, queries
    _blend(best_lam, v_perf, v_b, yaw_des, n_g, directional, cmd, ws)
    return best_h, best_lam, queries


# --------------------------------------------------------------------------------------------
# The fused step
# --------------------------------------------------------------------------------------------


@njit(cache=True)
def filter_core(x0, v_des, yaw_des, prev_cmd, tree, ptree, cfg, ws):
    """One safety-filter step on validated inputs; writes the O_* entries of ``ws.out``.

    cfg: the filter's StepConfig; ws: its Workspace (make_workspace). Plans are "prev_cmd
    for lat_steps (still in flight), candidate for per_steps, then the backup for n_backup
    steps", on the tube's two-rate schedule. h_T^Ω of x0 is that of the plan with the zero
    candidate: the backup from lat_steps on, to the same last sample. ws.traj (2, rows,
    MODEL_DIM): [0] for the plans judged, [1] keeps the zero plan's.
    """
    traj0 = ws.traj[1]
    lat_steps = cfg.lat_steps
    per_steps = cfg.per_steps
    n_backup = cfg.n_backup
    radius_m = cfg.radius_m
    hard_m = cfg.hard_m
    soft_m = cfg.soft_m
    band_m = cfg.band_m
    upper_m = cfg.upper_m
    tail_box_m = cfg.tail_box_m
    p = cfg.p
    dirs = ws.dirs
    clear = ws.clear
    planes = ws.planes
    anchor = ws.anchor
    tube = ws.tube
    ck = ws.ck
    box = ws.box
    cmd = ws.cmd
    out = ws.out
    px = x0[0]
    py = x0[1]
    pz = x0[2]
    clear_radius = radius_m + hard_m
    d_now, i_now = ik.nearest_to_point(tree, px, py, pz, upper_m)
    out[O_D_NOW] = d_now
    out[O_I_NOW] = i_now
    out[O_H_NOW] = d_now - clear_radius

    # h_T^Ω(x) of the backup (eq. 9); the plan does not depend on the performance filter.
    for i in range(4):
        cmd[i] = 0.0
    h_t, h_min, h_b, _, q0, _ = plan_barrier(
        x0, prev_cmd, lat_steps, cmd, 0, per_steps + n_backup, -1, math.inf, True, tree, traj0,
        cfg, ws,
    )  # fmt: skip
    out[O_H_T] = h_t
    out[O_H_B] = h_b
    out[O_H_MIN] = h_min
    # The point a hold sent now would hold: the one under way, or where the backup of the
    # zero plan begins (after the setpoint still in flight).
    for i in range(3):
        out[O_ANCHOR + i] = anchor[i] if anchor[3] > 0.5 else traj0[lat_steps, i]
    # Performance filter: v_perf for v_des, v_b for the zero command (DESIGN §3.4).
    # Reach: the widest band any direction can get, that of an approach at the full command.
    v_des_speed = math.sqrt(v_des[0] ** 2 + v_des[1] ** 2 + v_des[2] ** 2)
    reach = radius_m + soft_m + band_at(v_des_speed, 1.0, band_m, cfg.band_table, cfg.band_dv)
    n_dirs = tree_directions(
        ptree, px, py, pz, reach, radius_m, cfg.cover_slack_m, cfg.cover_tilt, cfg.max_dirs,
        ws.idx, ws.stack, dirs, clear, planes,
    )  # fmt: skip
    if n_dirs > 0 and i_now >= 0:
        # A coarse ptree moves points by up to a voxel: the nearest direction gets the exact
        # clearance when it points at the exact nearest point.
        ex, ey, ez = _unit_towards(tree, i_now, px, py, pz)
        if ex * dirs[0, 0] + ey * dirs[0, 1] + ez * dirs[0, 2] > 0.85:
            clear[0] = d_now - radius_m
    out[O_N_DIRS] = n_dirs
    # planes is free once the directions are found: it holds each one's braking-limit share.
    for j in range(n_dirs):
        planes[j] = band_weight(dirs[j, 0], dirs[j, 1])
    v_perf = out[O_V_PERF : O_V_PERF + 3]
    v_b = out[O_V_B : O_V_B + 3]
    out[O_PERF_LIMITED] = _constrain(v_des, n_dirs, v_perf, cfg, ws)
    _constrain(cmd[0:3], n_dirs, v_b, cfg, ws)
    _keep_observed(v_perf, v_des[2], cfg, ws)
    _keep_observed(v_b, 0.0, cfg, ws)

    # The blend (eqs. 22-23).
    # sample 0's tightened h in the zero plan (the recovery rule needs it)
    # (sample 0's box reaches halfway to sample 1, which prev_cmd sets: the same in every plan,
    # and so is ck's column 0)
    h0_zero = 0.0
    if i_now >= 0 and d_now < clear_radius:
        h0_zero = _sample_h(tree, ck, traj0, 0, lat_steps + per_steps + n_backup, upper_m)[0]
    gap = soft_m - hard_m
    lam = 0.0
    if h_t > 0.0:
        lam = 1.0 - math.exp(-3.0 * h_t / gap)
    out[O_LAMBDA_MAX] = lam
    _blend_directions(n_dirs, ws)
    _blend(lam, v_perf, v_b, yaw_des, n_dirs, cfg.directional, cmd, ws)
    lam_sent = lam  # the blend's λ if it is sent (the graded commit may lower it)

    # Discrete-time commit (DESIGN §3.5): hold the candidate for the commit hold, then back
    # up. Order: the blend, v_b, zero, then v_perf itself (the escape: zero failing means
    # h_T^Ω < 0, so λ = 0 and the blend is v_b, which is zero outside the soft margin; v_perf
    # is the planner's command through the performance filter, and one that moves away must
    # not be blocked). If none passes, the least unsafe (_least_unsafe).
    queries = q0
    recovering = i_now >= 0 and out[O_H_NOW] < 0.0
    # The checks' floors: a plan passes at h >= floor_ok (h_min >= floor_rec when recovering),
    # so the barrier need not look for lower values above them (trajectory_barrier).
    floor_ok = tube[TUBE_COMMIT_FLOOR]
    floor_rec = h0_zero - RECOVER_TOL_M if floor_ok < math.inf else math.inf
    out[O_RECOVERING] = 1.0 if recovering else 0.0
    vb_is_zero = v_b[0] == 0.0 and v_b[1] == 0.0 and v_b[2] == 0.0
    vp_is_zero = v_perf[0] == 0.0 and v_perf[1] == 0.0 and v_perf[2] == 0.0
    # v_perf equal to v_b up to rounding (both a push-out of the same constraints): one plan
    vp_is_vb = (
        abs(v_perf[0] - v_b[0]) + abs(v_perf[1] - v_b[1]) + abs(v_perf[2] - v_b[2]) <= _SAME_MPS
    )
    blend_is_vb = cmd[0] == v_b[0] and cmd[1] == v_b[1] and cmd[2] == v_b[2] and cmd[3] == 0.0
    v_esc = out[O_V_ESC : O_V_ESC + 3]
    for i in range(3):
        v_esc[i] = 0.0
    have_e = False
    h_e = -math.inf
    h_p = -math.inf  # h_T^Ω of v_perf's plan (p) and v_b's (v) in the commit check
    h_v = -math.inf
    commit = -1
    send_perf = False  # the candidate sent is v_perf (yaw rate 0), not the blend
    h_c = -math.inf
    if recovering:
        # Already inside the hard margin: every plan's h_T^Ω <= h(x0) < 0, so the check below
        # would reject all of them. Judge plans by "no worse than now, and stops" instead, in
        # the order v_perf (inside the soft margin it pushes out; an away command passes
        # unchanged), v_b, zero; if none passes, the least-unsafe ranking. "No worse": no
        # sample's bound is below sample 0's (its tightened h: the sampling interval around
        # now, which no command can change) by more than RECOVER_TOL_M.
        _load(cmd, v_perf)
        h_p, hm_p, hb_p, _, q, _ = _commit_plan(x0, prev_cmd, cmd, floor_rec, tree, cfg, ws)
        queries += q
        h_v = h_p  # v_b's own plan, if v_b is v_perf
        if hm_p >= h0_zero - RECOVER_TOL_M and hb_p >= 0.0:
            commit = C_CANDIDATE
            send_perf = True
            h_c = h_p
        elif not vb_is_zero and not vp_is_vb:
            _load(cmd, v_b)
            h_v, hm_v, hb_v, _, q, _ = _commit_plan(x0, prev_cmd, cmd, floor_rec, tree, cfg, ws)
            queries += q
            if hm_v >= h0_zero - RECOVER_TOL_M and hb_v >= 0.0:
                commit = C_V_B
                h_c = h_v
        if commit < 0 and h_min >= h0_zero - RECOVER_TOL_M and h_b >= 0.0:
            commit = C_ZERO
            h_c = h_t
    else:
        p_checked = False
        ux, uy, uz = _unit_towards(tree, i_now, px, py, pz)
        leaves = v_perf[0] * ux + v_perf[1] * uy + v_perf[2] * uz <= 0.0
        if lam == 0.0 and vb_is_zero and not vp_is_zero and leaves:
            # At λ = 0 outside the soft margin the blend is v_b = 0, a zero velocity, which
            # does not stop PX4 and would block a wish that leaves the nearest point (measured
            # through processes: zero sent while the planner commanded away). Judge the wish
            # first (yaw rate 0, as λ = 0 gives).
            _load(cmd, v_perf)
            h_p, _, _, _, q, _ = _commit_plan(x0, prev_cmd, cmd, floor_ok, tree, cfg, ws)
            queries += q
            p_checked = True
            if h_p >= 0.0:
                commit = C_CANDIDATE
                send_perf = True
                h_c = h_p
            _blend(lam, v_perf, v_b, yaw_des, n_dirs, cfg.directional, cmd, ws)  # again
        if commit < 0:
            # The graded commit: the blend passes if its plan keeps (1 - γ) of the h_T^Ω of
            # the plan under way (the zero plan: its tail), else the largest smaller λ that
            # does (_graded_search), else λ = 0's candidates below (the zero plan passes
            # whenever h_t >= 0, so the rule is recursively feasible). Plain: h_T^Ω >= 0.
            target = 0.0
            if cfg.graded:
                target = cfg.decay * max(h_t, 0.0)
            floor_c = target if floor_ok < math.inf else math.inf
            h_k, _, _, _, q, _ = _commit_plan(x0, prev_cmd, cmd, floor_c, tree, cfg, ws)
            queries += q
            # v_b's check, if the blend is v_b and was judged at v_b's floor
            vb_judged = blend_is_vb and floor_c == floor_ok
            h_v = h_k
            if h_k >= target:
                commit = C_CANDIDATE
                h_c = h_k
            elif cfg.graded and lam > 0.0 and h_t > target:
                h_g, lam_g, q = _graded_commit(
                    x0, prev_cmd, lam, h_t, target, v_perf, v_b, yaw_des, n_dirs, tree, cfg, ws
                )  # fmt: skip
                queries += q
                if h_g >= 0.0:
                    commit = C_CANDIDATE
                    h_c = h_g
                    lam_sent = lam_g
            if commit < 0 and not vb_is_zero:
                if not vb_judged:
                    _load(cmd, v_b)
                    h_v, _, _, _, q, _ = _commit_plan(x0, prev_cmd, cmd, floor_ok, tree, cfg, ws)
                    queries += q
                if h_v >= 0.0:
                    commit = C_V_B
                    h_c = h_v
        # Zero: its plan is the backup from x0 (prev_cmd still in flight), h_T^Ω.
        if commit < 0 and h_t >= 0.0:
            commit = C_ZERO
            h_c = h_t
        if commit < 0 and not vp_is_zero and not vp_is_vb and not p_checked:
            _load(cmd, v_perf)  # the escape (yaw rate 0, as λ = 0 gives)
            h_p, _, _, _, q, _ = _commit_plan(x0, prev_cmd, cmd, floor_ok, tree, cfg, ws)
            queries += q
            if h_p >= 0.0:
                commit = C_CANDIDATE
                send_perf = True
                h_c = h_p
    if commit < 0 and h_min < 0.0:
        # The escape, last in either order: away from the nearest point. v_b is zero outside
        # the soft margin and v_perf is the planner's wish, so without it a vehicle that no
        # plan can stop (a biased estimate sinking it to a floor, say) would be sent only
        # holds and wishes. Only where the backup itself enters the hard margin (h_min < 0):
        # a plan that fails only at T (h_b, not stopped) is not fled from a point far away.
        # Judged by the recovery rule when recovering, else by h_T^Ω >= 0.
        have_e = _escape_velocity(
            tree, i_now, px, py, pz, v_b, v_perf, n_dirs, v_esc, cfg, ws
        )  # fmt: skip
        if have_e:
            _load(cmd, v_esc)
            floor_e = floor_rec if recovering else floor_ok
            h_e, hm_e, hb_e, _, q, _ = _commit_plan(x0, prev_cmd, cmd, floor_e, tree, cfg, ws)
            queries += q
            if recovering:
                passes = hm_e >= h0_zero - RECOVER_TOL_M and hb_e >= 0.0
            else:
                passes = h_e >= 0.0
            if passes:
                commit = C_ESCAPE
                h_c = h_e
    out[O_LEAST_UNSAFE] = 0.0
    out[O_T_ENTRY] = math.inf
    if commit < 0:
        # Nothing passes: rank zero, v_b and v_perf (safety_filter step 4), each by what it
        # does when kept: the filter decides again every period, and while no plan passes a
        # command away keeps ranking first, so it is flown for more than the commit hold.
        # Judged on the commit plan instead (the command for the commit hold, then a hold
        # anchored where it begins, deeper in), a hold ranks above a command away for a
        # vehicle whose hold brakes slower than the command does (px4-v1.16 from 0.5 m/s).
        # One estimator tube for all (velocity-controlled through the latency and the commit
        # hold; throughout under a zero-velocity backup): it bounds the estimate's error,
        # whatever is sent; with each plan's own, a hold would rank above every command
        # merely for not being velocity-controlled (px4-v1.16's 1 m/s bias bound grows 0.2 m
        # over the 0.2 s hold, in any direction).
        keep = per_steps + n_backup
        k_rank = lat_steps + keep
        if p[mk.P_BACKUP_HOLD] > 0.5:
            k_rank = lat_steps + per_steps
        # Zero's kept plan is the zero plan itself (the backup from lat_steps to the last
        # sample): only its tube differs.
        n_zero = lat_steps + keep
        _, hm_z, _, _, q_z, k_z = trajectory_barrier(
            traj0, n_zero, tree, clear_radius, 0.0, 0.0, tube, min(k_rank, n_zero),
            tail_box_m, upper_m, ck, box, math.inf,
        )  # fmt: skip
        have_v = not vb_is_zero
        k_v, hm_v, q_v = _kept_plan(have_v, v_b, x0, prev_cmd, keep, k_rank, tree, cfg, ws)
        have_p = not vp_is_zero and not vp_is_vb
        k_p, hm_p, q_p = _kept_plan(have_p, v_perf, x0, prev_cmd, keep, k_rank, tree, cfg, ws)
        k_e, hm_e, q_e = _kept_plan(have_e, v_esc, x0, prev_cmd, keep, k_rank, tree, cfg, ws)
        queries += q_z + q_v + q_p + q_e
        ux, uy, uz = _unit_towards(tree, i_now, px, py, pz)
        ap_v = v_b[0] * ux + v_b[1] * uy + v_b[2] * uz
        ap_p = v_perf[0] * ux + v_perf[1] * uy + v_perf[2] * uz
        ap_e = v_esc[0] * ux + v_esc[1] * uy + v_esc[2] * uz
        commit, by, k_sent = _least_unsafe(
            k_z, hm_z, have_v, k_v, hm_v, ap_v, have_p, k_p, hm_p, ap_p, have_e, k_e, hm_e, ap_e
        )
        send_perf = commit == C_CANDIDATE
        if commit == C_ZERO:
            h_c = h_t
        elif commit == C_V_B:
            h_c = h_v
        elif commit == C_ESCAPE:
            h_c = h_e
        else:
            h_c = h_p
        out[O_LEAST_UNSAFE] = by
        if k_sent <= lat_steps + keep:
            out[O_T_ENTRY] = tube[int(tube[TUBE_T_AT]) + max(k_sent, 0)]  # -1: non-finite
    # Load the chosen command.
    if commit == C_ZERO:
        for i in range(4):
            cmd[i] = 0.0
    elif commit == C_V_B:
        _load(cmd, v_b)
    elif commit == C_ESCAPE:
        _load(cmd, v_esc)
    elif send_perf:
        _load(cmd, v_perf)
    # else: a blend, which cmd holds since its check
    out[O_LAMBDA] = lam_sent if commit == C_CANDIDATE and not send_perf else 0.0
    out[O_V_SAFE] = cmd[0]
    out[O_V_SAFE + 1] = cmd[1]
    out[O_V_SAFE + 2] = cmd[2]
    out[O_YAW_SAFE] = cmd[3]
    out[O_H_COMMIT] = h_c
    out[O_COMMIT] = commit
    out[O_QUERIES] = queries


@njit(cache=True)
def _kept_plan(use, v, x0, prev_cmd, keep_steps, k_vel, tree, cfg, ws):
    """(entry sample, h_min, queries) of the ranking's plan for the command v (3,; loaded into
    ws.cmd with yaw rate 0; v may be ws.cmd itself): prev_cmd for the latency (still in
    flight), then v kept for keep_steps; for a zero v, the backup instead (what a zero commit
    sends). (-1, -inf, 0) if not use. The estimator tube counts k_vel velocity-controlled
    steps; h_b is not judged."""
    if not use:
        return -1, -math.inf, 0
    cmd = ws.cmd
    _load(cmd, v)
    is_zero = cmd[0] == 0.0 and cmd[1] == 0.0 and cmd[2] == 0.0 and cmd[3] == 0.0
    steps_b = 0 if is_zero else keep_steps
    _, h_min, _, _, q, k_enter = plan_barrier(
        x0, prev_cmd, cfg.lat_steps, cmd, steps_b, keep_steps - steps_b, k_vel, math.inf, False,
        tree, ws.traj[0], cfg, ws,
    )  # fmt: skip
    return k_enter, h_min, q


@njit(cache=True)
def _load(cmd, v):
    """cmd = [v, yaw rate 0]."""
    for i in range(3):
        cmd[i] = v[i]
    cmd[3] = 0.0


@njit(cache=True)
def _unit_towards(tree, i_near, px, py, pz):
    """The unit vector from (px, py, pz) to the nearest point i_near (0 if none),
    normalised by the point's own distance. Not by the query's, which counts the point's
    growth (with_growth) and is negative inside a grown point (an old floor's, say), where
    the direction matters most. (A zero vector there left a vehicle held low over an aged
    floor without a push-out or an escape: 3 of 500 campaign runs went 1-3 cm inside the
    hard margin.)"""
    if i_near < 0:
        return 0.0, 0.0, 0.0
    pts = tree[0]
    dx = pts[i_near, 0] - px
    dy = pts[i_near, 1] - py
    dz = pts[i_near, 2] - pz
    d = math.sqrt(dx * dx + dy * dy + dz * dz)
    if d <= 1e-12:
        return 0.0, 0.0, 0.0
    return dx / d, dy / d, dz / d


@njit(cache=True)
def _rank(k_a, hm_a, ap_a, k_b, hm_b, ap_b):
    """(criterion, a above b): plan a against plan b when no plan passes (safety_filter step 4;
    k: entry sample, n + 1 if none, -1 for a non-finite plan; hm: tightened minimum of h,
    not combined with h_b; ap: the command's speed towards the nearest point, m/s).

    First the entry into the hard margin, later above: unlike h_T^Ω it does not saturate (a
    plan through an obstacle ends near -(radius + hard margin) whatever it does, a command
    away delays the entry). On the same sample the higher minimum of h (by more than
    LEAST_UNSAFE_TOL_M), then the slower approach (by more than LEAST_UNSAFE_TOL_MPS: a
    command that moves away is not beaten by zero on a tie); else RANK_ORDER (a tie)."""
    if k_a != k_b:
        return RANK_ENTRY, k_a > k_b
    if abs(hm_a - hm_b) > LEAST_UNSAFE_TOL_M:
        return RANK_H_MIN, hm_a > hm_b
    if abs(ap_a - ap_b) > LEAST_UNSAFE_TOL_MPS:
        return RANK_APPROACH, ap_a < ap_b
    return RANK_ORDER, False


@njit(cache=True)
def _vertical_room(observed_m, cfg):
    """The vertical speed (m/s) the filter may add towards the edge of observed space
    observed_m away: push_gain x the room left above the hard margin (inf: no edge)."""
    if observed_m == math.inf:
        return math.inf
    return max(cfg.push_gain * (observed_m - cfg.radius_m - cfg.hard_m), 0.0)


@njit(cache=True)
def _keep_observed(v, asked_z, cfg, ws):
    """Clamp v[2] (core z up, m/s) so that the filter does not itself move the vehicle up
    into space no scan could see (DESIGN §3.8; the column's room in ws.tube, this step's):
    slowing as for a surface at the column's end. asked_z, the planner's own vertical speed,
    is kept (the barrier judges it): only what the filter adds (a push-out, the escape) is
    clamped. A +-15 deg lidar never sees the ceiling right over its head. Downwards it is
    not clamped: the floor below is remembered (the memory's blind age); a first version
    that clamped descents too gave the same 150-run campaign outcomes."""
    up = max(_vertical_room(ws.tube[TUBE_OBSERVED_UP], cfg), asked_z)
    if v[2] > up:
        v[2] = up


@njit(cache=True)
def _escape_velocity(tree, i_near, px, py, pz, v_b, v_perf, n_dirs, out, cfg, ws):
    """The escape into out (3,): cfg.push_max away from the nearest point, through the
    performance filter (so that it does not run into another surface it sees); True if it is
    a command of its own (not zero, not v_b, not v_perf), else out is zeroed. ws.cmd is
    overwritten."""
    ux, uy, uz = _unit_towards(tree, i_near, px, py, pz)
    scratch = ws.cmd
    scratch[0] = -cfg.push_max * ux
    scratch[1] = -cfg.push_max * uy
    scratch[2] = -cfg.push_max * uz
    _keep_observed(scratch, 0.0, cfg, ws)
    _constrain(scratch[0:3], n_dirs, out, cfg, ws)
    _keep_observed(out, 0.0, cfg, ws)
    own = (
        abs(out[0]) + abs(out[1]) + abs(out[2]) > _SAME_MPS
        and abs(out[0] - v_b[0]) + abs(out[1] - v_b[1]) + abs(out[2] - v_b[2]) > _SAME_MPS
        and abs(out[0] - v_perf[0]) + abs(out[1] - v_perf[1]) + abs(out[2] - v_perf[2]) > _SAME_MPS
    )
    if not own:
        for i in range(3):
            out[i] = 0.0
    return own


@njit(cache=True)
def _least_unsafe(
    k_z, hm_z, have_v, k_v, hm_v, ap_v, have_p, k_p, hm_p, ap_p, have_e, k_e, hm_e, ap_e
):  # fmt: skip
    """(commit code, RANK_* that decided, entry sample of the sent plan): the first by _rank
    of zero (z, approach 0), v_b (v, if have_v), v_perf (p, if have_p) and the escape (e, if
    have_e), a tie keeping the earlier. The RANK_* is the deepest criterion needed to
    separate the sent plan from every other (RANK_ONLY if it was the only one)."""
    best = C_ZERO
    k_b = k_z
    hm_b = hm_z
    ap_b = 0.0
    if have_v and _rank(k_v, hm_v, ap_v, k_b, hm_b, ap_b)[1]:
        best = C_V_B
        k_b = k_v
        hm_b = hm_v
        ap_b = ap_v
    if have_p and _rank(k_p, hm_p, ap_p, k_b, hm_b, ap_b)[1]:
        best = C_CANDIDATE
        k_b = k_p
        hm_b = hm_p
        ap_b = ap_p
    if have_e and _rank(k_e, hm_e, ap_e, k_b, hm_b, ap_b)[1]:
        best = C_ESCAPE
        k_b = k_e
        hm_b = hm_e
        ap_b = ap_e
    by = 0
    if best != C_ZERO:
        by = max(by, _rank(k_b, hm_b, ap_b, k_z, hm_z, 0.0)[0])
    if have_v and best != C_V_B:
        by = max(by, _rank(k_b, hm_b, ap_b, k_v, hm_v, ap_v)[0])
    if have_p and best != C_CANDIDATE:
        by = max(by, _rank(k_b, hm_b, ap_b, k_p, hm_p, ap_p)[0])
    if have_e and best != C_ESCAPE:
        by = max(by, _rank(k_b, hm_b, ap_b, k_e, hm_e, ap_e)[0])
    return best, (by if by > 0 else RANK_ONLY), k_b


@njit(cache=True)
def state_is_sane(x, max_pos, max_vel, max_rate, max_motor, max_yaw, max_roll, max_pitch):
    """True if the 16-state is finite and inside the given physical bounds."""
    for i in range(x.shape[0]):
        if not math.isfinite(x[i]):
            return False
    for i in range(3):
        if abs(x[i]) > max_pos or abs(x[3 + i]) > max_vel or abs(x[9 + i]) > max_rate:
            return False
    for i in range(12, 16):
        if abs(x[i]) > max_motor:
            return False
    return abs(x[6]) <= max_roll and abs(x[7]) < max_pitch and abs(x[8]) <= max_yaw


def _tube(n_traj_rows):
    tube = np.zeros(TUBE_INT_G + 7 * n_traj_rows)
    tube[TUBE_OBSERVED_UP] = math.inf
    tube[TUBE_INT_GZ_AT] = TUBE_INT_G + n_traj_rows
    tube[TUBE_BIAS_AT] = TUBE_INT_G + 2 * n_traj_rows
    tube[TUBE_T_AT] = TUBE_INT_G + 6 * n_traj_rows
    tube[TUBE_K_FINE] = mk.UNIFORM  # until the filter sets its schedule
    return tube


class StepConfig(NamedTuple):
    """filter_core's packed configuration, one per filter (``SafetyFilter`` replaces hard_m
    and soft_m for a step whose cloud is stale). numba types it as one struct, so a kernel
    takes it whole instead of a list of positional arguments; keep every field's Python type
    as annotated (an int where int), or numba compiles another version."""

    p: np.ndarray  # the model's parameter array (ModelParams.as_array)
    dt_s: float  # the fine integration step, s
    lat_steps: int  # steps of the setpoint still in flight (the command latency)
    per_steps: int  # steps of the commit hold
    n_backup: int  # steps of the backup, to the horizon
    radius_m: float  # the vehicle's radius
    hard_m: float  # the hard margin (barrier), with the stale-cloud inflation
    soft_m: float  # the soft margin (performance filter), with the stale-cloud inflation
    band_m: float  # the performance filter's band beyond the soft margin
    band_table: np.ndarray  # its stopping-distance table (safety_filter.band_table)
    band_dv: float  # that table's speed step, m/s
    approach_tol: float  # the approach always allowed, m/s
    approach_rate: float  # and per metre of clearance beyond the soft margin, 1/s
    push_gain: float  # the push-out's gain inside the soft margin, 1/s
    push_max: float  # and its largest speed, m/s
    max_dirs: int  # the most directions the performance filter keeps
    cover_slack_m: float  # a direction's cover slack
    cover_tilt: float  # and tilt (tan), performance filter step 1
    stop_speed_mps: float  # h_b: "stopped" at T below this speed
    hb_time_s: float  # h_b's time scale, s
    tail_box_m: float  # the barrier's stationary tail box
    upper_m: float  # an upper bound on every distance the queries return
    directional: bool  # the blend removes the approach only (_blend)
    graded: bool  # the graded commit (filter_core's commit)
    decay: float  # its 1 - γ: exp(-barrier_decay_rate_per_s commit_hold_s)


class Workspace(NamedTuple):
    """Scratch arrays for filter_core, allocated once per filter (make_workspace)."""

    idx: np.ndarray  # (max_neighbours,) int64
    stack: np.ndarray  # (256,) int64, the tree walks' stack
    planes: np.ndarray  # (max_dirs,)
    dirs: np.ndarray  # (max_dirs, 3)
    clear: np.ndarray  # (max_dirs,)
    b0: np.ndarray  # (max_dirs,)
    push: np.ndarray  # (max_dirs,)
    bvec: np.ndarray  # (max_dirs,)
    anchor: np.ndarray  # (4,) the hold under way: point, flag
    tube: np.ndarray  # the estimator tube and the schedule (TUBE_*)
    traj: np.ndarray  # (2, rows, MODEL_DIM): [0] the plan being judged, [1] the zero plan's
    ck: np.ndarray  # (3, rows) per-sample tightening (_tightening)
    box: np.ndarray  # (6,) a sample's box
    cmd: np.ndarray  # (CMD_DIM,) the command being judged
    out: np.ndarray  # (OUT_DIM,) the step's results (O_*)
    gdirs: np.ndarray  # (max_dirs + 2, 3) the blend's directions (_blend_directions)
    gb: np.ndarray  # (max_dirs + 2,) the directional blend's bounds
    wv: np.ndarray  # (3,) the directional blend's v_perf - v_b
    va: np.ndarray  # (3,) the graded commit's motion along the obstacles
    last: np.ndarray  # (3,) int64: the last plan in traj[0]: samples, k_vel, h_b judged


def make_workspace(n_traj_rows: int, max_neighbours: int, max_dirs: int) -> Workspace:
    """Scratch arrays for filter_core (allocated once per filter)."""
    return Workspace(
        idx=np.empty(max_neighbours, dtype=np.int64),
        stack=np.empty(256, dtype=np.int64),
        planes=np.zeros(max_dirs),
        dirs=np.zeros((max_dirs, 3)),
        clear=np.zeros(max_dirs),
        b0=np.zeros(max_dirs),
        push=np.zeros(max_dirs),
        bvec=np.zeros(max_dirs),
        anchor=np.zeros(4),
        tube=_tube(n_traj_rows),
        traj=np.zeros((2, n_traj_rows, mk.MODEL_DIM)),
        ck=np.zeros((3, n_traj_rows)),
        box=np.zeros(6),
        cmd=np.zeros(mk.CMD_DIM),
        out=np.zeros(OUT_DIM),
        gdirs=np.zeros((max_dirs + 2, 3)),
        gb=np.zeros(max_dirs + 2),
        wv=np.zeros(3),
        va=np.zeros(3),
        last=np.zeros(3, dtype=np.int64),
    )
