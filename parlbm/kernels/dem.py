"""DEM kernels (numba): time integration, component positions, linked cells, contact forces.

Pure functions of arrays; no MPI, no objects. Particles 0..n-1 are owned, n..n+ng-1 are ghost
copies (read only). Quaternions are (w, x, y, z) and rotate body -> world. Angular velocities
are in the world frame; Euler's equations are evaluated in the body (principal) frame.

Gear predictor-corrector (Allen & Tildesley, app. E; Gear 1971), Nordsieck vectors scaled by
dt^k/k!: translation is 2nd order with 6 values (x, dt v, dt^2/2 a, ..., dt^5/120 x^(5)),
corrector coefficients for velocity-dependent forces (3/16, 251/360, 1, 11/18, 1/6, 1/60).
Angular velocity and quaternion are 1st-order equations with 6 values, coefficients
(95/288, 1, 25/24, 35/72, 5/48, 1/120). Storage: x, v and gx[:, 0:4] = scaled k = 2..5;
w and gw[:, 0:5] = scaled k = 1..5; q and gq[:, 0:5] = scaled k = 1..5.

Contact model (per pair of component spheres, or component and wall/obstacle), n the unit
normal from i to its partner, delta the overlap, vrel the velocity of i relative to the
partner at the contact point, vn = vrel . n (> 0 approaching):
  F_n = 4/3 E* sqrt(R*) delta^(3/2) + alpha sqrt(m* 4/3 E* sqrt(R*)) delta^(1/4) vn, clipped at >= 0
  (Tsuji et al. 1992 damping; alpha from the restitution coefficient, see contacts.py);
  tangential spring xi (kept per contact, rotated into the current tangent plane, magnitude
  kept), xi += vt dt, F_t = -k_t xi with k_t = 8 G* sqrt(R* delta) (Mindlin), limited to
  mu F_n (sliding: then xi = -F_t / k_t); no tangential dashpot (an explicit one of the normal
  dashpot's strength made multi-contact beds unstable at t_c/30 and spoilt the sticking
  impact); optional rolling torque -mu_r R* F_n w_rel/|w_rel|.
Force on i: -F_n n + F_t at the contact point; the torque is taken about i's centre of mass.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

GX = np.array([3.0 / 16.0, 251.0 / 360.0, 1.0, 11.0 / 18.0, 1.0 / 6.0, 1.0 / 60.0])
G1 = np.array([95.0 / 288.0, 1.0, 25.0 / 24.0, 35.0 / 72.0, 5.0 / 48.0, 1.0 / 120.0])
KEY_COMP = 64  # component index range in contact keys: key = partner * 64^2 + ci * 64 + cj


# ----------------------------------------------------------------------------- quaternions

@njit(cache=True, inline="always")
def _rotate(w, x, y, z, vx, vy, vz):
    """R v for the unit quaternion (w, x, y, z)."""
    tx = 2.0 * (y * vz - z * vy)
    ty = 2.0 * (z * vx - x * vz)
    tz = 2.0 * (x * vy - y * vx)
    return (vx + w * tx + (y * tz - z * ty), vy + w * ty + (z * tx - x * tz), vz + w * tz + (x * ty - y * tx))


@njit(cache=True, inline="always")
def rotate(q, vx, vy, vz):
    """R(q) v for a unit quaternion q = (w, x, y, z). Reads: q."""
    return _rotate(q[0], q[1], q[2], q[3], vx, vy, vz)


@njit(cache=True, inline="always")
def rotate_t(q, vx, vy, vz):
    """R(q)^T v (world -> body): the rotation by the conjugate. Reads: q."""
    return _rotate(q[0], -q[1], -q[2], -q[3], vx, vy, vz)


@njit(cache=True, inline="always")
def _angular_acceleration(q, w, t, inertia):
    """World-frame dw/dt from Euler's equations in the principal frame. Reads: all arguments."""
    bx, by, bz = rotate_t(q, w[0], w[1], w[2])
    tx, ty, tz = rotate_t(q, t[0], t[1], t[2])
    ix, iy, iz = inertia[0], inertia[1], inertia[2]
    ax = (tx + (iy - iz) * by * bz) / ix
    ay = (ty + (iz - ix) * bz * bx) / iy
    az = (tz + (ix - iy) * bx * by) / iz
    return rotate(q, ax, ay, az)


# ----------------------------------------------------------------------------- integrators

@njit(parallel=True, cache=True)
def gear_predict(n, dt, x, v, gx, w, gw, q, gq):
    """Gear predictor (Pascal triangle on the Nordsieck vectors) for particles 0..n-1.

    Reads: x, v, gx, w, gw, q, gq. Writes: x, v, gx, w, gw, q, gq (predicted).
    """
    for i in prange(n):
        for a in range(3):
            r0, r1, r2, r3, r4, r5 = x[i, a], v[i, a] * dt, gx[i, 0, a], gx[i, 1, a], gx[i, 2, a], gx[i, 3, a]
            x[i, a] = r0 + r1 + r2 + r3 + r4 + r5
            v[i, a] = (r1 + 2.0 * r2 + 3.0 * r3 + 4.0 * r4 + 5.0 * r5) / dt
            gx[i, 0, a] = r2 + 3.0 * r3 + 6.0 * r4 + 10.0 * r5
            gx[i, 1, a] = r3 + 4.0 * r4 + 10.0 * r5
            gx[i, 2, a] = r4 + 5.0 * r5
            _predict_first_order(w, gw, i, a)
        for a in range(4):
            _predict_first_order(q, gq, i, a)


@njit(inline="always")
def _predict_first_order(y, gy, i, a):
    """Gear (Pascal-triangle) prediction of a first-order variable y and its scaled
    derivatives gy[i, 0..4, a]."""
    r0, r1, r2, r3, r4, r5 = y[i, a], gy[i, 0, a], gy[i, 1, a], gy[i, 2, a], gy[i, 3, a], gy[i, 4, a]
    y[i, a] = r0 + r1 + r2 + r3 + r4 + r5
    gy[i, 0, a] = r1 + 2.0 * r2 + 3.0 * r3 + 4.0 * r4 + 5.0 * r5
    gy[i, 1, a] = r2 + 3.0 * r3 + 6.0 * r4 + 10.0 * r5
    gy[i, 2, a] = r3 + 4.0 * r4 + 10.0 * r5
    gy[i, 3, a] = r4 + 5.0 * r5


@njit(inline="always")
def _correct_first_order(y, gy, i, a, d, c1):
    """Gear correction of a first-order variable y (its scaled derivatives gy) by the
    difference d between the computed and the predicted first derivative times dt."""
    y[i, a] += c1[0] * d
    gy[i, 0, a] += d
    gy[i, 1, a] += c1[2] * d
    gy[i, 2, a] += c1[3] * d
    gy[i, 3, a] += c1[4] * d
    gy[i, 4, a] += c1[5] * d


@njit(parallel=True, cache=True)
def gear_correct(n, dt, x, v, gx, w, gw, q, gq, m, inertia, f, t, hf, ht, g, cx, c1):
    """Gear corrector with the forces at the predicted state, for particles 0..n-1.

    Acceleration (f + hf)/m + g, angular acceleration from torque t + ht (Euler's equations).
    Reads: f, t, hf, ht, m, inertia, g, cx, c1 (coefficients). Writes: x, v, gx, w, gw, q, gq.
    """
    h2 = 0.5 * dt * dt
    for i in prange(n):
        for a in range(3):
            d = h2 * ((f[i, a] + hf[i, a]) / m[i] + g[a]) - gx[i, 0, a]
            x[i, a] += cx[0] * d
            v[i, a] += cx[1] * d / dt
            gx[i, 0, a] += d
            gx[i, 1, a] += cx[3] * d
            gx[i, 2, a] += cx[4] * d
            gx[i, 3, a] += cx[5] * d
        tt = (t[i, 0] + ht[i, 0], t[i, 1] + ht[i, 1], t[i, 2] + ht[i, 2])
        al = _angular_acceleration(q[i], w[i], tt, inertia[i])
        for a in range(3):
            _correct_first_order(w, gw, i, a, dt * al[a] - gw[i, 0, a], c1)
        # dq/dt = 1/2 (0, w) * q with the corrected w
        qw, qx, qy, qz = q[i, 0], q[i, 1], q[i, 2], q[i, 3]
        wx, wy, wz = w[i, 0], w[i, 1], w[i, 2]
        dq = (0.5 * (-wx * qx - wy * qy - wz * qz), 0.5 * (wx * qw + wy * qz - wz * qy),
              0.5 * (wy * qw + wz * qx - wx * qz), 0.5 * (wz * qw + wx * qy - wy * qx))
        for a in range(4):
            _correct_first_order(q, gq, i, a, dt * dq[a] - gq[i, 0, a], c1)
        s = 1.0 / math.sqrt(q[i, 0] ** 2 + q[i, 1] ** 2 + q[i, 2] ** 2 + q[i, 3] ** 2)
        for a in range(4):
            q[i, a] *= s


@njit(parallel=True, cache=True)
def verlet_first(n, dt, x, v, gx, w, gw, q):
    """Velocity Verlet, first half: v += dt/2 a, x += dt v; w += dt/2 alpha, q <- exp(dt w) q.

    gx[:, 0] holds the last acceleration, gw[:, 0] the last angular acceleration (unscaled).
    Reads: gx, gw. Writes: x, v, w, q.
    """
    for i in prange(n):
        for a in range(3):
            v[i, a] += 0.5 * dt * gx[i, 0, a]
            x[i, a] += dt * v[i, a]
            w[i, a] += 0.5 * dt * gw[i, 0, a]
        wn = math.sqrt(w[i, 0] ** 2 + w[i, 1] ** 2 + w[i, 2] ** 2)
        if wn > 0.0:
            s = math.sin(0.5 * wn * dt) / wn
            rw, rx, ry, rz = math.cos(0.5 * wn * dt), s * w[i, 0], s * w[i, 1], s * w[i, 2]
            qw, qx, qy, qz = q[i, 0], q[i, 1], q[i, 2], q[i, 3]
            q[i, 0] = rw * qw - rx * qx - ry * qy - rz * qz
            q[i, 1] = rw * qx + rx * qw + ry * qz - rz * qy
            q[i, 2] = rw * qy - rx * qz + ry * qw + rz * qx
            q[i, 3] = rw * qz + rx * qy - ry * qx + rz * qw
            s = 1.0 / math.sqrt(q[i, 0] ** 2 + q[i, 1] ** 2 + q[i, 2] ** 2 + q[i, 3] ** 2)
            for a in range(4):
                q[i, a] *= s


@njit(parallel=True, cache=True)
def verlet_second(n, dt, v, gx, w, gw, q, m, inertia, f, t, hf, ht, g):
    """Velocity Verlet, second half: new accelerations, v += dt/2 a, w += dt/2 alpha.

    Reads: f, t, hf, ht, m, inertia, g, q. Writes: v, w, gx[:, 0], gw[:, 0].
    """
    for i in prange(n):
        for a in range(3):
            gx[i, 0, a] = (f[i, a] + hf[i, a]) / m[i] + g[a]
            v[i, a] += 0.5 * dt * gx[i, 0, a]
        tt = (t[i, 0] + ht[i, 0], t[i, 1] + ht[i, 1], t[i, 2] + ht[i, 2])
        al = _angular_acceleration(q[i], w[i], tt, inertia[i])
        for a in range(3):
            gw[i, 0, a] = al[a]
            w[i, a] += 0.5 * dt * al[a]


# ----------------------------------------------------------------------------- components and cells

@njit(cache=True)
def component_index(n, shape, type_first, type_count, cfirst, cpar, cloc):
    """Prefix sums: component range of each particle and the parent/local index of each component.

    Reads: shape, type_first, type_count. Writes: cfirst[0..n], cpar, cloc. Returns the count.
    """
    k = 0
    for i in range(n):
        cfirst[i] = k
        c = type_count[shape[i]]
        for j in range(c):
            cpar[k + j] = i
            cloc[k + j] = j
        k += c
    cfirst[n] = k
    return k


@njit(parallel=True, cache=True)
def component_positions(n, x, q, radius, shape, type_first, comp_off, comp_rad, cfirst, cx, cr):
    """World positions and radii of the components of particles 0..n-1.

    Reads: x, q, radius, shape, type_first, comp_off, comp_rad (unit volume-equivalent radius),
    cfirst. Writes: cx, cr.
    """
    for i in prange(n):
        s = type_first[shape[i]]
        R = radius[i]
        for k in range(cfirst[i], cfirst[i + 1]):
            c = s + k - cfirst[i]
            ox, oy, oz = rotate(q[i], R * comp_off[c, 0], R * comp_off[c, 1], R * comp_off[c, 2])
            cx[k, 0] = x[i, 0] + ox
            cx[k, 1] = x[i, 1] + oy
            cx[k, 2] = x[i, 2] + oz
            cr[k] = R * comp_rad[c]


@njit(cache=True)
def build_cells(nc, cx, lo, h, dims, cell_of, cell_start, items):
    """Linked cells by counting sort: items of cell c are items[cell_start[c]:cell_start[c+1]].

    Coordinates outside the box are clamped into the border cells (safe: clamping keeps
    points within one cell of each other within one cell index).
    Reads: cx, lo, h, dims. Writes: cell_of, cell_start, items.
    """
    ncell = dims[0] * dims[1] * dims[2]
    for c in range(ncell + 1):
        cell_start[c] = 0
    for k in range(nc):
        ijk = 0
        for a in range(3):
            j = int(math.floor((cx[k, a] - lo[a]) / h))
            j = min(max(j, 0), dims[a] - 1)
            ijk = ijk * dims[a] + j
        cell_of[k] = ijk
        cell_start[ijk + 1] += 1
    for c in range(ncell):
        cell_start[c + 1] += cell_start[c]
    for k in range(nc):
        c = cell_of[k]
        items[cell_start[c]] = k
        cell_start[c] += 1
    for c in range(ncell, 0, -1):
        cell_start[c] = cell_start[c - 1]
    cell_start[0] = 0


# ----------------------------------------------------------------------------- contact law

@njit(cache=True, inline="always")
def _contact(nx, ny, nz, delta, vx, vy, vz, rstar, mstar, es, gs, mu, alpha, xi, dt):
    """Hertz-Mindlin force on i for one contact (normal n from i to the partner).

    xi: tangential spring (3,), updated in place. Returns (fx, fy, fz, fn).
    """
    vn = vx * nx + vy * ny + vz * nz
    kh = 4.0 / 3.0 * es * math.sqrt(rstar)
    sd = math.sqrt(delta)
    fn = kh * delta * sd + alpha * math.sqrt(mstar * kh) * math.sqrt(sd) * vn
    if fn < 0.0:
        fn = 0.0
    tx, ty, tz = vx - vn * nx, vy - vn * ny, vz - vn * nz
    # rotate the old spring into the current tangent plane, keeping its length
    old = math.sqrt(xi[0] ** 2 + xi[1] ** 2 + xi[2] ** 2)
    if old > 0.0:
        p = xi[0] * nx + xi[1] * ny + xi[2] * nz
        ax, ay, az = xi[0] - p * nx, xi[1] - p * ny, xi[2] - p * nz
        an = math.sqrt(ax * ax + ay * ay + az * az)
        s = old / an if an > 0.0 else 0.0
        xi[0], xi[1], xi[2] = ax * s, ay * s, az * s
    xi[0] += tx * dt
    xi[1] += ty * dt
    xi[2] += tz * dt
    kt = 8.0 * gs * math.sqrt(rstar * delta)
    ftx, fty, ftz = -kt * xi[0], -kt * xi[1], -kt * xi[2]
    ft = math.sqrt(ftx * ftx + fty * fty + ftz * ftz)
    lim = mu * fn
    if ft > lim:
        s = lim / ft
        ftx, fty, ftz = ftx * s, fty * s, ftz * s
        xi[0], xi[1], xi[2] = -ftx / kt, -fty / kt, -ftz / kt  # the spring carries the sliding force
    return -fn * nx + ftx, -fn * ny + fty, -fn * nz + ftz, fn


@njit(cache=True, inline="always")
def _cross(ax, ay, az, bx, by, bz):
    return ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx


@njit(cache=True)
def _obstacle_gap(typ, par, px, py, pz):
    """Nearest surface point of a solid obstacle: (dist, nx, ny, nz) with n from the point
    towards the surface for a point outside (dist > 0), and towards the outside for a point
    inside (dist < 0: depth). Reads: par (box: min, max; sphere: centre, radius;
    cylinder: base, axis, radius, height)."""
    if typ == 1:  # sphere: distance to the surface along the centre line
        dx, dy, dz = par[0] - px, par[1] - py, par[2] - pz
        d = math.sqrt(dx * dx + dy * dy + dz * dz)
        if d == 0.0:
            return -par[3], 1.0, 0.0, 0.0
        return d - par[3], dx / d, dy / d, dz / d
    p = (px, py, pz)
    c = [0.0, 0.0, 0.0]
    if typ == 0:
        inside = True
        for a in range(3):
            c[a] = min(max(p[a], par[a]), par[3 + a])
            if p[a] <= par[a] or p[a] >= par[3 + a]:
                inside = False
        if inside:  # deepest face
            best, ba, bs = 1e300, 0, 1.0
            for a in range(3):
                if p[a] - par[a] < best:
                    best, ba, bs = p[a] - par[a], a, -1.0
                if par[3 + a] - p[a] < best:
                    best, ba, bs = par[3 + a] - p[a], a, 1.0
            n = [0.0, 0.0, 0.0]
            n[ba] = -bs  # from the point towards the surface is +bs; contact normal points inward
            return -best, n[0], n[1], n[2]
    else:  # cylinder
        ax = int(par[3])
        rad, hgt = par[4], par[5]
        t = p[ax] - par[ax]
        r = [p[a] - par[a] for a in range(3)]
        r[ax] = 0.0
        rho = math.sqrt(r[0] ** 2 + r[1] ** 2 + r[2] ** 2)
        if 0.0 < t < hgt and rho < rad:
            depths = (rad - rho, t, hgt - t)
            k = 0
            if depths[1] < depths[k]:
                k = 1
            if depths[2] < depths[k]:
                k = 2
            n = [0.0, 0.0, 0.0]
            if k == 0:
                if rho > 0.0:
                    for a in range(3):
                        n[a] = -r[a] / rho
                else:
                    n[(ax + 1) % 3] = -1.0
            elif k == 1:
                n[ax] = 1.0
            else:
                n[ax] = -1.0
            return -depths[k], n[0], n[1], n[2]
        tc = min(max(t, 0.0), hgt)
        s = min(rho, rad) / rho if rho > 0.0 else 0.0
        for a in range(3):
            c[a] = par[a] + r[a] * s
        c[ax] = par[ax] + tc
    dx, dy, dz = c[0] - px, c[1] - py, c[2] - pz
    d = math.sqrt(dx * dx + dy * dy + dz * dz)
    if d == 0.0:  # exactly on the surface: the normal of the face it lies on (no 0/0)
        n = [0.0, 0.0, 0.0]
        if typ == 0:
            for a in range(3):
                if p[a] <= par[a]:
                    n[a] = 1.0
                    break
                if p[a] >= par[3 + a]:
                    n[a] = -1.0
                    break
        else:
            ax = int(par[3])
            t = p[ax] - par[ax]
            if t <= 0.0:
                n[ax] = 1.0
            elif t >= par[5]:
                n[ax] = -1.0
            else:
                rho = 0.0
                for a in range(3):
                    if a != ax:
                        rho += (p[a] - par[a]) ** 2
                rho = math.sqrt(rho)
                for a in range(3):
                    if a != ax and rho > 0.0:
                        n[a] = -(p[a] - par[a]) / rho
        return 0.0, n[0], n[1], n[2]
    return d, dx / d, dy / d, dz / d


@njit(cache=True, inline="always")
def _insert(keys, ks, m, key, k):
    """Insert (key, k) into the sorted rows keys[:m], ks[:m]; returns m + 1."""
    j = m
    while j > 0 and keys[j - 1] > key:
        keys[j] = keys[j - 1]
        ks[j] = ks[j - 1]
        j -= 1
    keys[j] = key
    ks[j] = k
    return m + 1


@njit(parallel=True, cache=True)
def contact_forces(n, dt, pid, x, v, w, m, mat, cfirst, cpar, cloc, cx, cr,
                   cell_of, cell_start, items, dims,
                   wall_p, wall_n, wall_v, obs_type, obs_par, wall_mat,
                   estar, gstar, mu, alpha, mu_roll,
                   hn, hkey, hxi, nn, nkey, nxi, ckey, ck, f, t, ncont, cf):
    """Contact forces and torques on owned particles 0..n-1 from all particles (owned + ghost).

    For each owned particle the contacts (component pairs with its partners, walls, obstacles)
    are found in the linked cells, sorted by key = partner id * 64^2 + ci * 64 + cj (walls and
    obstacles have negative partner ids -1 - index) and summed in that order, so the result is
    the same whatever the decomposition. The spring of each contact is looked up by key in
    the old history (hn, hkey, hxi) and written to the new one (nn, nkey, nxi). Walls move in
    their plane with velocity wall_v (zero for fixed walls).
    Reads: everything before hn, and hn, hkey, hxi. Writes: nn, nkey, nxi, ckey, ck (scratch),
    f, t (contact force/torque), ncont (per particle: particle contacts, wall/obstacle contacts;
    ncont[i, 0] = -1 if the contact table overflowed), cf[i, e] (force on i of its contact e
    = nkey[i, e], written for wall and obstacle contacts only).
    """
    maxc = hkey.shape[1]
    nwall = wall_p.shape[0]
    nobs = obs_type.shape[0]
    S = KEY_COMP * KEY_COMP
    for i in prange(n):
        mc = 0
        overflow = False
        for k in range(cfirst[i], cfirst[i + 1]):
            ci = cloc[k]
            c0 = cell_of[k]
            iz = c0 % dims[2]
            iy = (c0 // dims[2]) % dims[1]
            ix = c0 // (dims[2] * dims[1])
            for ax in range(max(ix - 1, 0), min(ix + 2, dims[0])):
                for ay in range(max(iy - 1, 0), min(iy + 2, dims[1])):
                    for az in range(max(iz - 1, 0), min(iz + 2, dims[2])):
                        c = (ax * dims[1] + ay) * dims[2] + az
                        for it in range(cell_start[c], cell_start[c + 1]):
                            kk = items[it]
                            j = cpar[kk]
                            if j == i:
                                continue
                            dx = cx[kk, 0] - cx[k, 0]
                            dy = cx[kk, 1] - cx[k, 1]
                            dz = cx[kk, 2] - cx[k, 2]
                            rr = cr[k] + cr[kk]
                            if dx * dx + dy * dy + dz * dz < rr * rr:
                                if mc == maxc:
                                    overflow = True
                                else:
                                    mc = _insert(ckey[i], ck[i], mc, pid[j] * S + ci * KEY_COMP + cloc[kk], kk)
            for wl in range(nwall):
                s_ = ((cx[k, 0] - wall_p[wl, 0]) * wall_n[wl, 0] + (cx[k, 1] - wall_p[wl, 1]) * wall_n[wl, 1]
                      + (cx[k, 2] - wall_p[wl, 2]) * wall_n[wl, 2])
                if s_ < cr[k]:
                    if mc == maxc:
                        overflow = True
                    else:
                        mc = _insert(ckey[i], ck[i], mc, (-1 - wl) * S + ci * KEY_COMP, -1 - wl)
            for o in range(nobs):
                d, _, _, _ = _obstacle_gap(obs_type[o], obs_par[o], cx[k, 0], cx[k, 1], cx[k, 2])
                if d < cr[k]:
                    if mc == maxc:
                        overflow = True
                    else:
                        mc = _insert(ckey[i], ck[i], mc, (-1 - nwall - o) * S + ci * KEY_COMP, -1 - nwall - o)
        fx = fy = fz = 0.0
        tx = ty = tz = 0.0
        npp = 0
        npw = 0
        h = 0
        nh = hn[i]
        for e in range(mc):
            key = ckey[i, e]
            kk = ck[i, e]
            k = cfirst[i] + (key % S) // KEY_COMP  # floor modulo: also for negative partners
            while h < nh and hkey[i, h] < key:
                h += 1
            xi = nxi[i, e]
            if h < nh and hkey[i, h] == key:
                xi[0], xi[1], xi[2] = hxi[i, h, 0], hxi[i, h, 1], hxi[i, h, 2]
            else:
                xi[0] = xi[1] = xi[2] = 0.0
            nkey[i, e] = key
            ri = cr[k]
            wjx = wjy = wjz = 0.0
            if kk >= 0:
                j = cpar[kk]
                dx, dy, dz = cx[kk, 0] - cx[k, 0], cx[kk, 1] - cx[k, 1], cx[kk, 2] - cx[k, 2]
                d = math.sqrt(dx * dx + dy * dy + dz * dz)
                if d > 0.0:
                    nx, ny, nz = dx / d, dy / d, dz / d
                else:  # coincident centres: a fixed axis, opposite for the partner (no 0/0)
                    nx, ny, nz = (1.0 if pid[i] < pid[j] else -1.0), 0.0, 0.0
                rj = cr[kk]
                delta = ri + rj - d
                rstar = ri * rj / (ri + rj)
                mstar = m[i] * m[j] / (m[i] + m[j])
                mb = mat[j]
                pcx, pcy, pcz = cx[k, 0] + (ri - 0.5 * delta) * nx, cx[k, 1] + (ri - 0.5 * delta) * ny, \
                    cx[k, 2] + (ri - 0.5 * delta) * nz
                ux, uy, uz = _cross(w[j, 0], w[j, 1], w[j, 2], pcx - x[j, 0], pcy - x[j, 1], pcz - x[j, 2])
                vjx, vjy, vjz = v[j, 0] + ux, v[j, 1] + uy, v[j, 2] + uz
                wjx, wjy, wjz = w[j, 0], w[j, 1], w[j, 2]
                npp += 1
            else:
                o = -1 - kk
                if o < nwall:
                    nx, ny, nz = -wall_n[o, 0], -wall_n[o, 1], -wall_n[o, 2]
                    s_ = ((cx[k, 0] - wall_p[o, 0]) * wall_n[o, 0] + (cx[k, 1] - wall_p[o, 1]) * wall_n[o, 1]
                          + (cx[k, 2] - wall_p[o, 2]) * wall_n[o, 2])
                    delta = ri - s_
                    rstar = ri
                    vjx, vjy, vjz = wall_v[o, 0], wall_v[o, 1], wall_v[o, 2]
                else:
                    ob = o - nwall
                    d, nx, ny, nz = _obstacle_gap(obs_type[ob], obs_par[ob], cx[k, 0], cx[k, 1], cx[k, 2])
                    delta = ri - d
                    rstar = ri * obs_par[ob, 3] / (ri + obs_par[ob, 3]) if obs_type[ob] == 1 else ri
                    vjx = vjy = vjz = 0.0
                mstar = m[i]
                mb = wall_mat
                pcx, pcy, pcz = cx[k, 0] + (ri - 0.5 * delta) * nx, cx[k, 1] + (ri - 0.5 * delta) * ny, \
                    cx[k, 2] + (ri - 0.5 * delta) * nz
                npw += 1
            ux, uy, uz = _cross(w[i, 0], w[i, 1], w[i, 2], pcx - x[i, 0], pcy - x[i, 1], pcz - x[i, 2])
            ma = mat[i]
            gx_, gy_, gz_, fn = _contact(nx, ny, nz, delta, v[i, 0] + ux - vjx, v[i, 1] + uy - vjy,
                                         v[i, 2] + uz - vjz, rstar, mstar, estar[ma, mb], gstar[ma, mb],
                                         mu[ma, mb], alpha[ma, mb], xi, dt)
            fx += gx_
            fy += gy_
            fz += gz_
            if kk < 0:
                cf[i, e, 0], cf[i, e, 1], cf[i, e, 2] = gx_, gy_, gz_
            qx, qy, qz = _cross(pcx - x[i, 0], pcy - x[i, 1], pcz - x[i, 2], gx_, gy_, gz_)
            tx += qx
            ty += qy
            tz += qz
            if mu_roll > 0.0:
                rx, ry, rz = w[i, 0] - wjx, w[i, 1] - wjy, w[i, 2] - wjz
                rn = math.sqrt(rx * rx + ry * ry + rz * rz)
                if rn > 0.0:
                    sr = mu_roll * rstar * fn / rn
                    tx -= sr * rx
                    ty -= sr * ry
                    tz -= sr * rz
        nn[i] = mc
        f[i, 0], f[i, 1], f[i, 2] = fx, fy, fz
        t[i, 0], t[i, 1], t[i, 2] = tx, ty, tz
        ncont[i, 0] = -1 if overflow else npp
        ncont[i, 1] = npw


# ----------------------------------------------------------------------------- calibration and shapes

@njit(cache=True)
def hertz_restitution(alpha, steps):
    """Restitution of the dimensionless damped Hertz impact x'' = -x^(3/2) - alpha x^(1/4) x',
    x(0) = 0, x'(0) = 1, force clipped at >= 0 (as in the contact law): RK4, `steps` steps per
    unit time. Returns (e, contact time) in those units. Reads/Writes: nothing."""
    h = 1.0 / steps
    x, u, tm = 0.0, 1.0, 0.0
    for _ in range(100 * steps):
        k1x, k1u = u, _acc(x, u, alpha)
        k2x, k2u = u + 0.5 * h * k1u, _acc(x + 0.5 * h * k1x, u + 0.5 * h * k1u, alpha)
        k3x, k3u = u + 0.5 * h * k2u, _acc(x + 0.5 * h * k2x, u + 0.5 * h * k2u, alpha)
        k4x, k4u = u + h * k3u, _acc(x + h * k3x, u + h * k3u, alpha)
        xn = x + h / 6.0 * (k1x + 2 * k2x + 2 * k3x + k4x)
        un = u + h / 6.0 * (k1u + 2 * k2u + 2 * k3u + k4u)
        if xn <= 0.0:
            frac = x / (x - xn)
            return -(u + frac * (un - u)), tm + frac * h
        x, u, tm = xn, un, tm + h
    return 0.0, tm


@njit(cache=True, inline="always")
def _acc(x, u, alpha):
    if x <= 0.0:
        return 0.0
    a = -(x ** 1.5) - alpha * x ** 0.25 * u
    return a if a < 0.0 else 0.0


@njit(cache=True)
def column_moments(cen, rad, x0, y0, h, nx, ny):
    """Volume moments of a union of spheres by columns along z: midpoint rule in x and y,
    exact integration along z of the union of the spheres' chords.

    Returns [V, Sx, Sy, Sz, Sxx, Syy, Szz, Sxy, Sxz, Syz] (integrals of 1, x, ..., y z).
    Reads: cen (k, 3), rad (k,). Writes: nothing.
    """
    k = rad.shape[0]
    out = np.zeros(10)
    lo = np.empty(k)
    hi = np.empty(k)
    for i in range(nx):
        x = x0 + (i + 0.5) * h
        for j in range(ny):
            y = y0 + (j + 0.5) * h
            m = 0
            for s in range(k):
                r2 = rad[s] ** 2 - (x - cen[s, 0]) ** 2 - (y - cen[s, 1]) ** 2
                if r2 > 0.0:
                    c = math.sqrt(r2)
                    a, b = cen[s, 2] - c, cen[s, 2] + c
                    p = m
                    while p > 0 and lo[p - 1] > a:
                        lo[p], hi[p] = lo[p - 1], hi[p - 1]
                        p -= 1
                    lo[p], hi[p] = a, b
                    m += 1
            p = 0
            while p < m:
                a, b = lo[p], hi[p]
                p += 1
                while p < m and lo[p] <= b:
                    b = max(b, hi[p])
                    p += 1
                L, Z, Z2 = b - a, 0.5 * (b * b - a * a), (b ** 3 - a ** 3) / 3.0
                out[0] += L
                out[1] += x * L
                out[2] += y * L
                out[3] += Z
                out[4] += x * x * L
                out[5] += y * y * L
                out[6] += Z2
                out[7] += x * y * L
                out[8] += x * Z
                out[9] += y * Z
    for s in range(10):
        out[s] *= h * h
    return out
