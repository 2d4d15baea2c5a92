"""Compiled (numba) inner loops of the tracker: background difference and shadows, projection, field
sampling, skeleton, skinning, Jacobian rows, triangle coverage.

Each function here is the one implementation of its computation; the modules that own the concepts
(``cameras``, ``distance``, ``body``, ``contour``) call them with plain float64 / intp arrays and keep the
documented APIs. They are compiled on first use and cached beside this file (``cache=True``), so a fresh
install pays the compilation (a few seconds) once. Loops are per row, with no temporaries: the tracker
works on a few hundred rows per step, where numpy's per-call overhead dominated.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

_JIT = dict(cache=True, nogil=True, error_model="numpy")


# ------------------------------------------------------------------ silhouettes
@njit(**_JIT)
def _binned_median(values, lo, hi, bins):
    """Median of ``values`` (n,) to within (hi - lo) / bins, from a histogram over [lo, hi] (values outside
    are counted in the end bins): O(n) whatever the values, where a selection degrades on the many equal
    values that pixel arithmetic produces."""
    counts = np.zeros(bins, np.int64)
    scale = bins / (hi - lo)
    for v in values:
        counts[min(bins - 1, max(0, int((v - lo) * scale)))] += 1
    half = 0.5 * values.size
    total = 0
    for i in range(bins):
        if total + counts[i] >= half:
            return lo + (i + (half - total) / max(counts[i], 1)) / scale
        total += counts[i]
    return hi


@njit(**_JIT)
def background_statistics(img, bg, step, fit_gain, inliers):
    """Gain (3,) and noise of ``img`` against ``bg`` (H, W, 3) uint8 from every ``step``-th pixel of every
    ``step``-th row (from ``step // 2``). Gain (when ``fit_gain``, else ones): per channel the median ratio
    img / bg over samples neither dark (bg >= 16) nor saturated (< 250), then the least-squares ratio over
    those within ``inliers`` x the median largest-channel difference (the person and its shadow left out),
    clipped to [0.25, 4]. Noise: the median largest-channel |img - gain * bg| of all samples (medians
    binned: ratios to 0.0015, differences to 1/16)."""
    H, W = img.shape[0], img.shape[1]
    o = step // 2
    n = ((H - o + step - 1) // step) * ((W - o + step - 1) // step)
    si = np.empty((n, 3))
    sb = np.empty((n, 3))
    ok = np.empty(n, np.bool_)
    k = 0
    m = 0
    for y in range(o, H, step):
        for x in range(o, W, step):
            good = True
            for c in range(3):
                si[k, c] = img[y, x, c]
                sb[k, c] = bg[y, x, c]
                if sb[k, c] < 16.0 or sb[k, c] >= 250.0 or si[k, c] >= 250.0:
                    good = False
            ok[k] = good
            m += good
            k += 1
    gain = np.ones(3)
    if fit_gain and m >= 50:
        idx = np.flatnonzero(ok)
        ratio = np.empty(m)
        for c in range(3):
            for j in range(m):
                ratio[j] = si[idx[j], c] / sb[idx[j], c]
            gain[c] = _binned_median(ratio, 0.25, 4.0, 2500)
        res = np.empty(m)
        for j in range(m):
            k = idx[j]
            res[j] = max(abs(si[k, 0] - gain[0] * sb[k, 0]), abs(si[k, 1] - gain[1] * sb[k, 1]), abs(si[k, 2] - gain[2] * sb[k, 2]))
        limit = inliers * max(_binned_median(res, 0.0, 256.0, 4096), 1.0)
        num = np.zeros(3)
        den = np.zeros(3)
        for j in range(m):
            if res[j] <= limit:
                k = idx[j]
                for c in range(3):
                    num[c] += si[k, c] * sb[k, c]
                    den[c] += sb[k, c] * sb[k, c]
        for c in range(3):
            gain[c] = min(4.0, max(0.25, num[c] / max(den[c], 1e-6)))
    d = np.empty(n)
    for k in range(n):
        d[k] = max(abs(si[k, 0] - gain[0] * sb[k, 0]), abs(si[k, 1] - gain[1] * sb[k, 1]), abs(si[k, 2] - gain[2] * sb[k, 2]))
    return gain, _binned_median(d, 0.0, 256.0, 4096)


@njit(**_JIT)
def background_difference(img, bg, gain, threshold, shadow, min_brightness, max_brightness, chroma2, noise2):
    """Per pixel of ``img``, ``bg`` (H, W, 3) uint8 against the gained background ``E = gain * bg``
    (gain (3,) float; E rounded to integers and saturated at 255): ``diff`` (H, W) uint8, the largest
    per-channel |img - E|; ``raw`` (H, W) uint8, 255 where diff > ``threshold`` (an
    int); ``shade`` (H, W) uint8, 255 where the pixel would be foreground but is a shadow (when
    ``shadow``): brightness ratio ``a = I.E / E.E`` in [min_brightness, max_brightness] and
    ``|I - a E|^2 <= chroma2 * a * I.E + noise2``."""
    H, W = img.shape[0], img.shape[1]
    diff = np.zeros((H, W), np.uint8)
    raw = np.zeros((H, W), np.uint8)
    shade = np.zeros((H, W), np.uint8)
    lut = np.empty((3, 256), np.int32)
    for c in range(3):
        for v in range(256):
            lut[c, v] = min(255, int(gain[c] * v + 0.5))
    for y in range(H):
        for x in range(W):
            i0, i1, i2 = np.int32(img[y, x, 0]), np.int32(img[y, x, 1]), np.int32(img[y, x, 2])
            e0, e1, e2 = lut[0, bg[y, x, 0]], lut[1, bg[y, x, 1]], lut[2, bg[y, x, 2]]
            d = max(abs(i0 - e0), abs(i1 - e1), abs(i2 - e2))
            if d <= threshold:
                diff[y, x] = d
                continue
            if shadow:
                ie = float(i0 * e0 + i1 * e1 + i2 * e2)
                a = ie / max(float(e0 * e0 + e1 * e1 + e2 * e2), 1.0)
                if min_brightness <= a <= max_brightness and float(i0 * i0 + i1 * i1 + i2 * i2) - a * ie <= chroma2 * a * ie + noise2:
                    shade[y, x] = 255
                    diff[y, x] = d
                    continue
            diff[y, x] = d
            raw[y, x] = 255
    return diff, raw, shade


@njit(**_JIT)
def background_at(img, bg, gain, uv, valid, limit, radius):
    """(N,) bool: pixel ``uv[i]`` (N, 2) of ``img``, ``bg`` (H, W, 3) uint8 and its four neighbours at
    +-``radius`` px all lie in the image and differ from the gained background (gain (3,)) by less than
    ``limit`` in every channel (rows with ``valid[i]`` False are False)."""
    H, W = img.shape[0], img.shape[1]
    out = np.zeros(uv.shape[0], np.bool_)
    for i in range(uv.shape[0]):
        if not valid[i]:
            continue
        x0 = int(np.floor(uv[i, 0] + 0.5))
        y0 = int(np.floor(uv[i, 1] + 0.5))
        ok = True
        for k in range(5):
            x = x0 + (radius if k == 1 else -radius if k == 2 else 0)
            y = y0 + (radius if k == 3 else -radius if k == 4 else 0)
            if x < 0 or y < 0 or x >= W or y >= H:
                ok = False
                break
            for c in range(3):
                if abs(img[y, x, c] - gain[c] * bg[y, x, c]) >= limit:
                    ok = False
            if not ok:
                break
        out[i] = ok
    return out


# ------------------------------------------------------------------ cameras
@njit(**_JIT)
def project_rows(X, cam, focal, centre, radial, tangential, R, T, jacobian):
    """Distorted pinhole projection of points X (N, 3), row i by camera ``cam[i]`` of the stacked camera
    parameters focal (C, 2), centre (C, 2), radial (C, 3) (k1, k2, k3), tangential (C, 2) (p1, p2),
    R (C, 3, 3), T (C, 3) (x_cam = R X + T, OpenCV's model). Returns pixels (N, 2), d(uv)/dX (N, 2, 3)
    (zeros unless ``jacobian``) and the in-front mask (N,)."""
    N = X.shape[0]
    uv = np.empty((N, 2))
    J = np.zeros((N, 2, 3))
    valid = np.empty(N, dtype=np.bool_)
    for i in range(N):
        c = cam[i]
        xc0 = R[c, 0, 0] * X[i, 0] + R[c, 0, 1] * X[i, 1] + R[c, 0, 2] * X[i, 2] + T[c, 0]
        xc1 = R[c, 1, 0] * X[i, 0] + R[c, 1, 1] * X[i, 1] + R[c, 1, 2] * X[i, 2] + T[c, 1]
        z = R[c, 2, 0] * X[i, 0] + R[c, 2, 1] * X[i, 1] + R[c, 2, 2] * X[i, 2] + T[c, 2]
        ok = z > 1e-6
        valid[i] = ok
        iz = 1.0 / z if ok else 1.0
        x = xc0 * iz
        y = xc1 * iz
        k1, k2, k3 = radial[c, 0], radial[c, 1], radial[c, 2]
        p1, p2 = tangential[c, 0], tangential[c, 1]
        xx, yy, xy = x * x, y * y, x * y
        r2 = xx + yy
        rad = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        dx = x * rad + 2.0 * p1 * xy + p2 * (r2 + 2.0 * xx)
        dy = y * rad + 2.0 * p2 * xy + p1 * (r2 + 2.0 * yy)
        fx, fy = focal[c, 0], focal[c, 1]
        uv[i, 0] = fx * dx + centre[c, 0]
        uv[i, 1] = fy * dy + centre[c, 1]
        if jacobian:
            drad = k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2)
            off = 2.0 * (xy * drad + x * p1 + y * p2)  # d x'/dy = d y'/dx
            a00 = fx * (rad + 2.0 * xx * drad + 2.0 * p1 * y + 6.0 * p2 * x)  # d u / d x
            a11 = fy * (rad + 2.0 * yy * drad + 2.0 * p2 * x + 6.0 * p1 * y)  # d v / d y
            a01 = fx * off
            a10 = fy * off
            for k in range(3):
                qx = (R[c, 0, k] - x * R[c, 2, k]) * iz  # d x / d X_k
                qy = (R[c, 1, k] - y * R[c, 2, k]) * iz
                J[i, 0, k] = a00 * qx + a01 * qy
                J[i, 1, k] = a10 * qx + a11 * qy
    return uv, J, valid


# ------------------------------------------------------------------ distance fields
@njit(**_JIT)
def bilinear(flat, start, w, h, x0, y0, cam, uv):
    """Bilinear distance (N,) and gradient (N, 2) at image points uv (N, 2), row i in the field of
    ``cam[i]``: fields stored row-major in ``flat`` from offset start[c], w[c] x h[c] pixels, pixel
    (0, 0) at image point (x0[c], y0[c]). Outside a field the distance grows by the distance to its
    border and the gradient points away from it."""
    N = uv.shape[0]
    d = np.empty(N)
    grad = np.empty((N, 2))
    for i in range(N):
        c = cam[i]
        wc, hc = w[c], h[c]
        x = uv[i, 0] - x0[c]
        y = uv[i, 1] - y0[c]
        xc = min(max(x, 0.0), wc - 1.000001)
        yc = min(max(y, 0.0), hc - 1.000001)
        ix = int(xc)
        iy = int(yc)
        fx = xc - ix
        fy = yc - iy
        i00 = start[c] + iy * wc + ix
        d00 = flat[i00]
        d10 = flat[i00 + 1]
        d01 = flat[i00 + wc]
        d11 = flat[i00 + wc + 1]
        top = d00 + fx * (d10 - d00)
        bottom = d01 + fx * (d11 - d01)
        d[i] = top + fy * (bottom - top)
        grad[i, 0] = (d10 - d00) + fy * ((d11 - d01) - (d10 - d00))
        grad[i, 1] = bottom - top
        ox = x - xc
        oy = y - yc
        if ox != 0.0 or oy != 0.0:
            off = math.sqrt(ox * ox + oy * oy)
            d[i] += off
            grad[i, 0] = ox / off
            grad[i, 1] = oy / off
    return d, grad


# ------------------------------------------------------------------ skeleton
@njit(**_JIT)
def _rodrigues(ax, ay, az, out):
    angle = math.sqrt(ax * ax + ay * ay + az * az)
    if angle < 1e-12:
        x = y = z = 0.0
    else:
        x, y, z = ax / angle, ay / angle, az / angle
    s, c = math.sin(angle), math.cos(angle)
    t = 1.0 - c
    out[0, 0] = c + x * x * t
    out[0, 1] = x * y * t - z * s
    out[0, 2] = x * z * t + y * s
    out[1, 0] = x * y * t + z * s
    out[1, 1] = c + y * y * t
    out[1, 2] = y * z * t - x * s
    out[2, 0] = x * z * t - y * s
    out[2, 1] = y * z * t + x * s
    out[2, 2] = c + z * z * t


@njit(**_JIT)
def _matmul3(a, b, out):
    for i in range(3):
        for j in range(3):
            out[i, j] = a[i, 0] * b[0, j] + a[i, 1] * b[1, j] + a[i, 2] * b[2, j]


@njit(**_JIT)
def kinematics(params, n_dof, joint_mean, joint_basis_flat, frames, parents, order, root, dof_joints, dof_axes_idx):
    """The skeleton posed for ``params`` (P,) = [translation 3, rotation 3, angles D, shape t].

    joint_mean (J, 3) and joint_basis_flat (t, 3J): regressed rest joints and their shape motion;
    frames (J, 3, 3) orthonormal rest frames; parents (J,) (-1 = root); order (J,) joints parents first;
    dof_joints, dof_axes_idx (D,): the joint and local axis of each DOF. Returns rest joints (J, 3),
    world rotations (J, 3, 3), posed joint centres (J, 3), skinning transforms (J, 3, 4), world DOF
    axes (D, 3) (``R_parent frame J_l(theta) e``) and the world axes of the rotation parameters (3, 3).
    """
    J = joint_mean.shape[0]
    nb = joint_basis_flat.shape[0]
    b = params[6 + n_dof:]
    j_rest = joint_mean.copy()
    for t in range(nb):
        bt = b[t]
        if bt != 0.0:
            for j in range(J):
                for k in range(3):
                    j_rest[j, k] += bt * joint_basis_flat[t, 3 * j + k]
    pose = np.zeros((J, 3))
    w0, w1, w2 = params[3], params[4], params[5]
    for k in range(3):  # root: frames[root]^T w
        pose[root, k] = frames[root, 0, k] * w0 + frames[root, 1, k] * w1 + frames[root, 2, k] * w2
    for d in range(n_dof):
        pose[dof_joints[d], dof_axes_idx[d]] = params[6 + d]
    rot = np.empty((J, 3, 3))
    pos = np.empty((J, 3))
    A = np.empty((J, 3, 4))
    r = np.empty((3, 3))
    fr = np.empty((3, 3))
    local = np.empty((3, 3))
    for n in range(J):
        j = order[n]
        _rodrigues(pose[j, 0], pose[j, 1], pose[j, 2], r)
        _matmul3(frames[j], r, fr)
        _matmul3(fr, frames[j].T, local)
        p = parents[j]
        if p < 0:
            rot[j] = local
            for k in range(3):
                pos[j, k] = j_rest[j, k] + params[k]
        else:
            _matmul3(rot[p], local, rot[j])
            for k in range(3):
                s = 0.0
                for m in range(3):
                    s += rot[p, k, m] * (j_rest[j, m] - j_rest[p, m])
                pos[j, k] = pos[p, k] + s
        for k in range(3):
            A[j, k, 0] = rot[j, k, 0]
            A[j, k, 1] = rot[j, k, 1]
            A[j, k, 2] = rot[j, k, 2]
            A[j, k, 3] = pos[j, k] - (rot[j, k, 0] * j_rest[j, 0] + rot[j, k, 1] * j_rest[j, 1] + rot[j, k, 2] * j_rest[j, 2])
    # DOF axes: R_parent frame J_l(theta) e, J_l(theta) e = e + c1 theta x e + c2 (theta theta_e - e |theta|^2)
    dof_axes = np.empty((n_dof, 3))
    col = np.empty(3)
    for d in range(n_dof):
        j = dof_joints[d]
        a = dof_axes_idx[d]
        th = pose[j]
        phi2 = th[0] * th[0] + th[1] * th[1] + th[2] * th[2]
        if phi2 < 1e-12:
            c1, c2 = 0.5, 1.0 / 6.0
        else:
            ps = math.sqrt(phi2)
            c1, c2 = (1.0 - math.cos(ps)) / phi2, (ps - math.sin(ps)) / (phi2 * ps)
        e0 = 1.0 if a == 0 else 0.0
        e1 = 1.0 if a == 1 else 0.0
        e2 = 1.0 if a == 2 else 0.0
        col[0] = e0 + c1 * (th[1] * e2 - th[2] * e1) + c2 * (th[0] * th[a] - e0 * phi2)
        col[1] = e1 + c1 * (th[2] * e0 - th[0] * e2) + c2 * (th[1] * th[a] - e1 * phi2)
        col[2] = e2 + c1 * (th[0] * e1 - th[1] * e0) + c2 * (th[2] * th[a] - e2 * phi2)
        p = parents[j]
        for k in range(3):
            f = frames[j, k, 0] * col[0] + frames[j, k, 1] * col[1] + frames[j, k, 2] * col[2]
            fr[0, k] = f  # frame @ col, kept in a scratch row
        for k in range(3):
            if p < 0:
                dof_axes[d, k] = fr[0, k]
            else:
                dof_axes[d, k] = rot[p, k, 0] * fr[0, 0] + rot[p, k, 1] * fr[0, 1] + rot[p, k, 2] * fr[0, 2]
    # world axes of the rotation parameters: rows of J_l(w)^T
    rot_axes = np.empty((3, 3))
    phi2 = w0 * w0 + w1 * w1 + w2 * w2
    if phi2 < 1e-12:
        c1, c2 = 0.5, 1.0 / 6.0
    else:
        ps = math.sqrt(phi2)
        c1, c2 = (1.0 - math.cos(ps)) / phi2, (ps - math.sin(ps)) / (phi2 * ps)
    wv = (w0, w1, w2)
    for i in range(3):
        for j in range(3):
            kij = 0.0  # [w]x entry (i, j)
            if i == 0 and j == 1:
                kij = -w2
            elif i == 0 and j == 2:
                kij = w1
            elif i == 1 and j == 0:
                kij = w2
            elif i == 1 and j == 2:
                kij = -w0
            elif i == 2 and j == 0:
                kij = -w1
            elif i == 2 and j == 1:
                kij = w0
            kk = wv[i] * wv[j] - (phi2 if i == j else 0.0)  # ([w]x^2)_ij
            rot_axes[j, i] = (1.0 if i == j else 0.0) + c1 * kij + c2 * kk
    return j_rest, rot, pos, A, dof_axes, rot_axes


# ------------------------------------------------------------------ skinning
@njit(**_JIT)
def skin(A, influences, influence_weights, mean, basis, b):
    """Linear blend skinning of n vertices: transforms A (J, 3, 4), influences / influence_weights (n, s)
    (joint index, weight), rest positions mean (n, 3), PCA directions basis (n, 3, t), shape b (t,).
    Returns posed vertices (n, 3), shaped rest vertices (n, 3), blended rotations (n, 3, 3)."""
    n, s = influences.shape
    nb = b.shape[0]
    v = np.empty((n, 3))
    rest = np.empty((n, 3))
    blended = np.empty((n, 3, 3))
    m = np.empty((3, 4))
    for i in range(n):
        for k in range(3):
            acc = mean[i, k]
            for t in range(nb):
                acc += basis[i, k, t] * b[t]
            rest[i, k] = acc
        m[:] = 0.0
        for q in range(s):
            wq = influence_weights[i, q]
            if wq != 0.0:
                a = influences[i, q]
                for r in range(3):
                    for c in range(4):
                        m[r, c] += wq * A[a, r, c]
        for r in range(3):
            v[i, r] = m[r, 0] * rest[i, 0] + m[r, 1] * rest[i, 1] + m[r, 2] * rest[i, 2] + m[r, 3]
            for c in range(3):
                blended[i, r, c] = m[r, c]
    return v, rest, blended


# ------------------------------------------------------------------ Jacobian rows
@njit(**_JIT)
def jacobian_rows(force, vertices, rest, blended, A, pos, root, rot_axes, dof_axes, dof_joints, influences,
                  influence_weights, dof_weights, dof_weight_sums, basis, joint_shape, n_params, with_shape, paper_shape):
    """Rows ``force_i . d v_i / d params`` (N, P) of posed vertices (N, 3) for 3-vectors force (N, 3).

    Translation: f; rotation: ((v - P_root) x f) . axes; DOF d: u_d . sum_s w_sd (y_s x f) -
    W_d f . (u_d x P_d) with y_s = A_s v_rest (dof_weights (N, s, D): the weight of influence s where it
    moves with DOF d; dof_weight_sums (N, D)); shape (``with_shape``): (Rb^T f) . B_i plus, unless
    ``paper_shape``, f . sum_s w_s joint_shape[s] (joint_shape (J, 3, t): how the shape moves each posed
    joint beyond its rotation).
    """
    N = force.shape[0]
    D = dof_axes.shape[0]
    s_n = influences.shape[1]
    nb = basis.shape[2]
    out = np.zeros((N, n_params))
    ud_x_pd = np.empty((D, 3))
    for d in range(D):
        u = dof_axes[d]
        p = pos[dof_joints[d]]
        ud_x_pd[d, 0] = u[1] * p[2] - u[2] * p[1]
        ud_x_pd[d, 1] = u[2] * p[0] - u[0] * p[2]
        ud_x_pd[d, 2] = u[0] * p[1] - u[1] * p[0]
    g = np.empty(3)
    for i in range(N):
        f0, f1, f2 = force[i, 0], force[i, 1], force[i, 2]
        out[i, 0], out[i, 1], out[i, 2] = f0, f1, f2
        r0 = vertices[i, 0] - pos[root, 0]
        r1 = vertices[i, 1] - pos[root, 1]
        r2 = vertices[i, 2] - pos[root, 2]
        c0, c1, c2 = r1 * f2 - r2 * f1, r2 * f0 - r0 * f2, r0 * f1 - r1 * f0
        for k in range(3):
            out[i, 3 + k] = c0 * rot_axes[k, 0] + c1 * rot_axes[k, 1] + c2 * rot_axes[k, 2]
        for d in range(D):
            out[i, 6 + d] = -dof_weight_sums[i, d] * (f0 * ud_x_pd[d, 0] + f1 * ud_x_pd[d, 1] + f2 * ud_x_pd[d, 2])
        for q in range(s_n):
            if influence_weights[i, q] == 0.0:
                continue
            a = influences[i, q]
            y0 = A[a, 0, 0] * rest[i, 0] + A[a, 0, 1] * rest[i, 1] + A[a, 0, 2] * rest[i, 2] + A[a, 0, 3]
            y1 = A[a, 1, 0] * rest[i, 0] + A[a, 1, 1] * rest[i, 1] + A[a, 1, 2] * rest[i, 2] + A[a, 1, 3]
            y2 = A[a, 2, 0] * rest[i, 0] + A[a, 2, 1] * rest[i, 1] + A[a, 2, 2] * rest[i, 2] + A[a, 2, 3]
            g[0], g[1], g[2] = y1 * f2 - y2 * f1, y2 * f0 - y0 * f2, y0 * f1 - y1 * f0
            for d in range(D):
                wd = dof_weights[i, q, d]
                if wd != 0.0:
                    out[i, 6 + d] += wd * (g[0] * dof_axes[d, 0] + g[1] * dof_axes[d, 1] + g[2] * dof_axes[d, 2])
        if with_shape and nb:
            b0 = blended[i, 0, 0] * f0 + blended[i, 1, 0] * f1 + blended[i, 2, 0] * f2  # Rb^T f
            b1 = blended[i, 0, 1] * f0 + blended[i, 1, 1] * f1 + blended[i, 2, 1] * f2
            b2 = blended[i, 0, 2] * f0 + blended[i, 1, 2] * f1 + blended[i, 2, 2] * f2
            for t in range(nb):
                out[i, 6 + D + t] = b0 * basis[i, 0, t] + b1 * basis[i, 1, t] + b2 * basis[i, 2, t]
            if not paper_shape:
                for q in range(s_n):
                    wq = influence_weights[i, q]
                    if wq == 0.0:
                        continue
                    a = influences[i, q]
                    for t in range(nb):
                        out[i, 6 + D + t] += wq * (f0 * joint_shape[a, 0, t] + f1 * joint_shape[a, 1, t] + f2 * joint_shape[a, 2, t])
    return out


# ------------------------------------------------------------------ triangle coverage
@njit(**_JIT)
def paint_triangles(pts, faces, bits, h, w):
    """(h, w) uint8: at each pixel the bitwise or of ``bits[n]`` (m,) uint8 over the triangles ``faces``
    (m, 3) of the points pts (k, 2) (pixel coordinates of this mask) that cover the pixel's centre (integer
    coordinates; either winding; edges included): one pass gives several triangle sets' coverage (one
    bit each)."""
    out = np.zeros((h, w), dtype=np.uint8)
    for n in range(faces.shape[0]):
        ia, ib, ic = faces[n, 0], faces[n, 1], faces[n, 2]
        ax, ay = pts[ia, 0], pts[ia, 1]
        bx, by = pts[ib, 0], pts[ib, 1]
        cx, cy = pts[ic, 0], pts[ic, 1]
        area = (bx - ax) * (cy - ay) - (by - ay) * (cx - ax)
        if area == 0.0:
            continue
        sgn = 1.0 if area > 0.0 else -1.0
        x0 = max(int(math.ceil(min(ax, bx, cx))), 0)
        x1 = min(int(math.floor(max(ax, bx, cx))), w - 1)
        y0 = max(int(math.ceil(min(ay, by, cy))), 0)
        y1 = min(int(math.floor(max(ay, by, cy))), h - 1)
        eps = -1e-9 * abs(area)
        b = bits[n]
        for y in range(y0, y1 + 1):
            for x in range(x0, x1 + 1):
                e0 = sgn * ((bx - ax) * (y - ay) - (by - ay) * (x - ax))
                e1 = sgn * ((cx - bx) * (y - by) - (cy - by) * (x - bx))
                e2 = sgn * ((ax - cx) * (y - cy) - (ay - cy) * (x - cx))
                if e0 >= eps and e1 >= eps and e2 >= eps:
                    out[y, x] |= b
    return out


# ------------------------------------------------------------------ contour generators and the outline
@njit(**_JIT)
def generator_flags(v, faces, edge_faces, edges, boundary, centres):
    """(C, k) bool: vertices of v (k, 3) on a contour-generator edge seen from each camera centre
    centres (C, 3): an edge (E, 2) whose two faces edge_faces (E, 2) of faces (m, 3) face the camera
    differently, or a boundary edge (E,) of a front-facing face."""
    C = centres.shape[0]
    m = faces.shape[0]
    facing = np.empty((C, m), dtype=np.bool_)
    for f in range(m):
        a, b, c = faces[f, 0], faces[f, 1], faces[f, 2]
        ax, ay, az = v[b, 0] - v[a, 0], v[b, 1] - v[a, 1], v[b, 2] - v[a, 2]
        bx, by, bz = v[c, 0] - v[a, 0], v[c, 1] - v[a, 1], v[c, 2] - v[a, 2]
        nx, ny, nz = ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx
        for q in range(C):
            facing[q, f] = ((v[a, 0] - centres[q, 0]) * nx + (v[a, 1] - centres[q, 1]) * ny
                            + (v[a, 2] - centres[q, 2]) * nz) < 0.0
    flags = np.zeros((C, v.shape[0]), dtype=np.bool_)
    for e in range(edges.shape[0]):
        for q in range(C):
            fa = facing[q, edge_faces[e, 0]]
            if fa != facing[q, edge_faces[e, 1]] or (boundary[e] and fa):
                flags[q, edges[e, 0]] = True
                flags[q, edges[e, 1]] = True
    return flags


@njit(**_JIT)
def generator_rows(v, blended_rot, rest_normals, gc, gv, cam, uv_all, front, focal, centre, radial, tangential, R, T,
                   sizes, border):
    """Contour-generator rows i (proxy vertex gv[i] of v (k, 3) seen in camera cam[i], the gc[i]-th of the
    projections uv_all (C', k, 2) with in-front mask front (C', k)): the vertex's pixel uv (n, 2), its unit
    outward image normal (n, 2) (the image direction of a 1 cm step along the skinned normal
    ``blended_rot[gv] @ rest_normals[gv]``, projected as ``project_rows`` does with the stacked camera
    parameters) and keep (n,) bool: in front and at least ``border`` px inside the image of size
    sizes (C, 2) (width, height)."""
    n = gv.shape[0]
    uv = np.empty((n, 2))
    X = np.empty((n, 3))
    for i in range(n):
        j = gv[i]
        uv[i, 0] = uv_all[gc[i], j, 0]
        uv[i, 1] = uv_all[gc[i], j, 1]
        for a in range(3):
            vn = blended_rot[j, a, 0] * rest_normals[j, 0] + blended_rot[j, a, 1] * rest_normals[j, 1] \
                + blended_rot[j, a, 2] * rest_normals[j, 2]
            X[i, a] = v[j, a] + 0.01 * vn
    step = project_rows(X, cam, focal, centre, radial, tangential, R, T, False)[0]
    out = np.empty((n, 2))
    keep = np.empty(n, dtype=np.bool_)
    for i in range(n):
        dx = step[i, 0] - uv[i, 0]
        dy = step[i, 1] - uv[i, 1]
        norm = max(math.sqrt(dx * dx + dy * dy), 1e-12)
        out[i, 0] = dx / norm
        out[i, 1] = dy / norm
        c = cam[i]
        keep[i] = (front[gc[i], gv[i]] and uv[i, 0] >= border and uv[i, 1] >= border
                   and uv[i, 0] <= sizes[c, 0] - 1.0 - border and uv[i, 1] <= sizes[c, 1] - 1.0 - border)
    return uv, out, keep


@njit(**_JIT)
def outline_points(uv_vertices, faces, cam, uv, outward, cell, probe):
    """(n,) bool: which points uv (n, 2), seen in cameras cam (n,), lie on the outer outline of the
    projected mesh uv_vertices (C, k, 2): the cell ``probe`` cells beyond the point along its outward
    image normal outward (n, 2) is not covered. Coverage: every vertex and face centre splatted into
    cells of ``cell`` pixels over each camera's box plus a margin, closed by one cell (3 x 3)."""
    C, k = uv_vertices.shape[0], uv_vertices.shape[1]
    margin = 2.0 * probe * cell
    lo = np.empty((C, 2))
    size = np.empty((C, 2), dtype=np.intp)
    for c in range(C):
        for a in range(2):
            mn, mx = np.inf, -np.inf
            for i in range(k):
                x = uv_vertices[c, i, a]
                mn = min(mn, x)
                mx = max(mx, x)
            lo[c, a] = mn - margin
            size[c, a] = int(math.ceil((mx + margin - lo[c, a]) / cell)) + 1
    W = 1
    H = 1
    for c in range(C):
        W = max(W, size[c, 0])
        H = max(H, size[c, 1])
    grid = np.zeros((C, H, W), dtype=np.uint8)
    inv = 1.0 / cell
    for c in range(C):
        for i in range(k):
            grid[c, int((uv_vertices[c, i, 1] - lo[c, 1]) * inv), int((uv_vertices[c, i, 0] - lo[c, 0]) * inv)] = 1
        for f in range(faces.shape[0]):
            a, b, d = faces[f, 0], faces[f, 1], faces[f, 2]
            x = (uv_vertices[c, a, 0] + uv_vertices[c, b, 0] + uv_vertices[c, d, 0]) * (1.0 / 3.0)
            y = (uv_vertices[c, a, 1] + uv_vertices[c, b, 1] + uv_vertices[c, d, 1]) * (1.0 / 3.0)
            grid[c, int((y - lo[c, 1]) * inv), int((x - lo[c, 0]) * inv)] = 1
    dil = np.zeros_like(grid)  # closing = dilation then erosion, 3 x 3, cells outside the grid ignored
    for c in range(C):
        for y in range(H):
            for x in range(W):
                if grid[c, y, x]:
                    for yy in range(max(y - 1, 0), min(y + 2, H)):
                        for xx in range(max(x - 1, 0), min(x + 2, W)):
                            dil[c, yy, xx] = 1
    keep = np.empty(uv.shape[0], dtype=np.bool_)
    for i in range(uv.shape[0]):
        c = cam[i]
        px = int(math.floor((uv[i, 0] + probe * cell * outward[i, 0] - lo[c, 0]) * inv))
        py = int(math.floor((uv[i, 1] + probe * cell * outward[i, 1] - lo[c, 1]) * inv))
        covered = False
        if 0 <= px < size[c, 0] and 0 <= py < size[c, 1]:
            covered = True  # eroded value: every in-grid neighbour of the dilated grid set
            for yy in range(max(py - 1, 0), min(py + 2, H)):
                for xx in range(max(px - 1, 0), min(px + 2, W)):
                    if not dil[c, yy, xx]:
                        covered = False
        keep[i] = not covered
    return keep


@njit(**_JIT)
def nearest_points(q, u):
    """For each point q (m, 2): the index of the nearest of u (n, 2) (n >= 1) and the squared distance."""
    m = q.shape[0]
    idx = np.empty(m, dtype=np.intp)
    d2 = np.empty(m)
    for i in range(m):
        best, bj = np.inf, 0
        for j in range(u.shape[0]):
            dx = q[i, 0] - u[j, 0]
            dy = q[i, 1] - u[j, 1]
            dd = dx * dx + dy * dy
            if dd < best:
                best, bj = dd, j
        idx[i] = bj
        d2[i] = best
    return idx, d2


@njit(**_JIT)
def contour_residuals(X, cam, focal, centre, radial, tangential, R, T, flat, start, w, h, x0, y0, n_field, target, normal):
    """Residuals (N,) in pixels of the posed row vertices X (N, 3), row i seen by camera cam[i]
    (``project_rows``' camera stacks): rows [0, n_field) read the signed distance field of their camera
    (``bilinear``' field stack), the others the offset of the projection from target (N, 2) along the unit
    image normal (N, 2). Also the pixels (N, 2) and each row's 3D force (N, 3): the row's image direction
    (field gradient or normal) through the projection Jacobian, ``J_proj^T g``."""
    uv, J, _ = project_rows(X, cam, focal, centre, radial, tangential, R, T, True)
    N = X.shape[0]
    r = np.empty(N)
    force = np.empty((N, 3))
    d, grad = bilinear(flat, start, w, h, x0, y0, cam[:n_field], uv[:n_field])
    for i in range(N):
        if i < n_field:
            r[i] = d[i]
            g0, g1 = grad[i, 0], grad[i, 1]
        else:
            g0, g1 = normal[i, 0], normal[i, 1]
            r[i] = (uv[i, 0] - target[i, 0]) * g0 + (uv[i, 1] - target[i, 1]) * g1
        for k in range(3):
            force[i, k] = J[i, 0, k] * g0 + J[i, 1, k] * g1
    return uv, r, force
