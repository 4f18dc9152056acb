"""DEM particles: structure-of-arrays storage, clump shapes and their mass properties, scene groups.

Shapes. Every particle has a shape type (index into a :class:`ShapeTable`) and a scale, its
volume-equivalent radius R. A shape lists its component spheres in the body frame for R = 1:
offsets from the centre of mass along the principal axes of inertia, and radii. Type 0 is
the sphere (one component, offset 0, radius 1). Mass m = rho V R^3 and principal inertia
rho J R^5 with V and J of the unit shape.

Mass properties of a union of overlapping spheres (:func:`mass_properties`): column
integration, midpoint rule on an n x n grid in x and y and exact integration along z of the
union of the spheres' chords (overlaps counted once). With n = 400 (default) volume, centre
of mass and principal inertia agree with the exact values of a sphere and of a two-sphere
lens to about 1e-5 relative (tests/test_dem_shapes.py); done once per clump type.

Tetrahedron (built in, after Leonardi et al.'s tetrahedral composite): four equal spheres
at the vertices of a regular tetrahedron with sphere radius r = 0.6 a (a: edge length), so
neighbouring spheres overlap (centre distance a < 2 r) and the clump is a compact, rounded
stone with a concave-free core; then scaled to the group's volume-equivalent diameter.
User clumps ``components = [[x, y, z, r], ...]`` are scaled the same way.

Storage (:class:`ParticleStore`): rows 0..n-1 are owned particles, n..n+ng-1 ghost copies.
Fields (FIELDS): id, x (centre of mass), v, q (orientation quaternion w, x, y, z, body ->
world), w (angular velocity, world frame), m, inertia (principal, body frame), radius
(volume-equivalent), mat (material index), shape (shape type), Gear derivatives gx, gw, gq,
contact force/torque f, t, external (hydrodynamic) force/torque hf, ht, and the contact
history hn (count), hkey (sorted contact keys), hxi (tangential springs).
Nothing here is collective.
"""
from __future__ import annotations

import math

import numpy as np

from parlbm.kernels.dem import column_moments

TETRA_RATIO = 0.6  # component radius / edge length of the built-in tetrahedron
MASS_GRID = 400    # columns per axis of the mass-property integration
MAX_COMPONENTS = 64


def mass_properties(components, n=MASS_GRID):
    """Volume, centre of mass, inertia tensor (unit density, about the centre of mass),
    principal moments (ascending) and rotation (columns: principal axes, det +1) of a union of
    spheres ``components`` [[x, y, z, r], ...]."""
    c = np.asarray(components, dtype=float).reshape(-1, 4)
    lo = (c[:, :3] - c[:, 3:]).min(axis=0)
    hi = (c[:, :3] + c[:, 3:]).max(axis=0)
    h = max(hi[0] - lo[0], hi[1] - lo[1]) / n
    nx, ny = int(math.ceil((hi[0] - lo[0]) / h)), int(math.ceil((hi[1] - lo[1]) / h))
    # integrate relative to the bounding box centre (better conditioned second moments)
    mid = 0.5 * (lo + hi)
    cen = np.ascontiguousarray(c[:, :3] - mid)
    M = column_moments(cen, np.ascontiguousarray(c[:, 3]), lo[0] - mid[0], lo[1] - mid[1], h, nx, ny)
    V = M[0]
    s = M[1:4] / V
    sxx, syy, szz, sxy, sxz, syz = M[4:10] / V
    C = np.array([[sxx, sxy, sxz], [sxy, syy, syz], [sxz, syz, szz]]) - np.outer(s, s)
    inertia = V * (np.trace(C) * np.eye(3) - C)
    moments, axes = np.linalg.eigh(inertia)
    if np.linalg.det(axes) < 0:
        axes[:, 2] *= -1.0
    return V, s + mid, inertia, moments, axes


def quat_from_matrix(R):
    """Unit quaternion (w, x, y, z) of a rotation matrix (Shepperd's method)."""
    R = np.asarray(R, dtype=float)
    t = np.trace(R)
    if t > 0:
        s = 2.0 * math.sqrt(1.0 + t)
        q = [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    else:
        i = int(np.argmax(np.diag(R)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * math.sqrt(1.0 + R[i, i] - R[j, j] - R[k, k])
        q = [0.0] * 4
        q[0] = (R[k, j] - R[j, k]) / s
        q[1 + i] = 0.25 * s
        q[1 + j] = (R[j, i] + R[i, j]) / s
        q[1 + k] = (R[k, i] + R[i, k]) / s
    q = np.array(q)
    return q / np.linalg.norm(q) * (1 if q[0] >= 0 else -1)


def quat_matrix(q):
    """Rotation matrices of quaternions q (..., 4)."""
    w, x, y, z = np.moveaxis(np.asarray(q, dtype=float), -1, 0)
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1)], -2)


def quat_mul(a, b):
    """Hamilton product a b of quaternions (..., 4)."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack([aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw], -1)


def tetrahedron_components():
    """Built-in tetrahedron: 4 spheres of radius TETRA_RATIO * a at the vertices (edge a = 1)."""
    v = np.array([[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]], float) / math.sqrt(8.0)
    return np.hstack([v, np.full((4, 1), TETRA_RATIO)])


class ShapeTable:
    """Unit shapes (volume-equivalent radius 1) in their principal frames.

    Arrays: ``first``/``count`` (per type: range in the component table), ``off`` (K, 3) and
    ``rad`` (K,) of the components, ``volume`` (per type, = 4/3 pi), ``inertia`` (per type,
    (3,), unit density), ``bound`` (per type: bounding radius about the centre of mass),
    ``frame`` (per type: quaternion of the principal frame relative to the user's frame).
    """

    def __init__(self):
        self._keys, self._rows = {}, []
        self.add(("sphere",), [[0.0, 0.0, 0.0, 1.0]])

    def add(self, key, components):
        """Type index of the shape ``components`` (user units; scaled to unit volume-equivalent radius)."""
        if key in self._keys:
            return self._keys[key]
        c = np.asarray(components, dtype=float).reshape(-1, 4)
        if len(c) > MAX_COMPONENTS:
            raise ValueError(f"a clump may have at most {MAX_COMPONENTS} components, got {len(c)}")
        if len(c) == 1:
            off, rad, axes = np.zeros((1, 3)), np.ones(1), np.eye(3)
            inertia = np.full(3, 0.4 * 4.0 / 3.0 * math.pi)
        else:
            V, com, _, _, axes = mass_properties(c)
            s = (3.0 * V / (4.0 * math.pi)) ** (-1.0 / 3.0)
            off = (c[:, :3] - com) @ axes * s
            rad = c[:, 3] * s
            _, _, _, inertia, _ = mass_properties(np.hstack([off, rad[:, None]]))
        self._keys[key] = len(self._rows)
        self._rows.append((off, rad, inertia, quat_from_matrix(axes)))
        self._build()
        return self._keys[key]

    def _build(self):
        counts = [len(r[1]) for r in self._rows]
        self.count = np.array(counts, dtype=np.int64)
        self.first = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)
        self.off = np.ascontiguousarray(np.vstack([r[0] for r in self._rows]))
        self.rad = np.concatenate([r[1] for r in self._rows])
        self.volume = np.full(len(self._rows), 4.0 / 3.0 * math.pi)
        self.inertia = np.array([r[2] for r in self._rows])
        self.bound = np.array([np.max(np.linalg.norm(r[0], axis=1) + r[1]) for r in self._rows])
        self.frame = np.array([r[3] for r in self._rows])
        self.max_component = np.array([r[1].max() for r in self._rows])

    def __len__(self):
        return len(self._rows)


# ----------------------------------------------------------------------------- storage

def fields(max_contacts):
    """Per-particle fields: name -> (trailing shape, dtype)."""
    mc = int(max_contacts)
    f8, i8, i4 = np.float64, np.int64, np.int32
    return {
        "id": ((), i8), "x": ((3,), f8), "v": ((3,), f8), "q": ((4,), f8), "w": ((3,), f8),
        "m": ((), f8), "inertia": ((3,), f8), "radius": ((), f8), "mat": ((), i4), "shape": ((), i4),
        "gx": ((4, 3), f8), "gw": ((5, 3), f8), "gq": ((5, 4), f8),
        "f": ((3,), f8), "t": ((3,), f8), "hf": ((3,), f8), "ht": ((3,), f8),
        "hn": ((), i4), "hkey": ((mc,), i8), "hxi": ((mc, 3), f8),
    }


GHOST_FIELDS = ("id", "x", "v", "q", "w", "m", "radius", "mat", "shape")


class ParticleStore:
    """Structure of arrays with capacity growth. ``n`` owned rows, then ``ng`` ghost rows.

    Every field is an attribute (an array of ``capacity`` rows). ``record_dtype`` /
    ``ghost_dtype`` are the structured dtypes of one particle's full state / ghost state.
    """

    def __init__(self, max_contacts=24, capacity=64):
        self.spec = fields(max_contacts)
        self.max_contacts = int(max_contacts)
        self.record_dtype = np.dtype([(k, dt, sh) for k, (sh, dt) in self.spec.items()])
        self.ghost_dtype = np.dtype([(k, self.spec[k][1], self.spec[k][0]) for k in GHOST_FIELDS])
        self.n = self.ng = 0
        self.capacity = 0
        self.reserve(capacity)

    def reserve(self, rows):
        """Make room for ``rows`` rows (owned + ghosts), keeping the first n + ng."""
        if rows <= self.capacity:
            return
        cap = max(int(rows), 2 * self.capacity, 64)
        keep = self.n + self.ng
        for k, (sh, dt) in self.spec.items():
            new = np.zeros((cap,) + sh, dtype=dt)
            if self.capacity:
                new[:keep] = getattr(self, k)[:keep]
            setattr(self, k, new)
        # second history buffer (double buffering of the contact table)
        self.hn2 = np.zeros(cap, np.int32)
        self.hkey2 = np.zeros((cap, self.max_contacts), np.int64)
        self.hxi2 = np.zeros((cap, self.max_contacts, 3))
        self.capacity = cap

    def swap_history(self):
        """The new contact table (hn2, hkey2, hxi2) becomes the current one."""
        self.hn, self.hn2 = self.hn2, self.hn
        self.hkey, self.hkey2 = self.hkey2, self.hkey
        self.hxi, self.hxi2 = self.hxi2, self.hxi

    def records(self, rows=None, dtype=None):
        """Structured array of the given owned rows (default: all owned) in ``dtype``."""
        dtype = self.record_dtype if dtype is None else dtype
        rows = np.arange(self.n) if rows is None else rows
        out = np.empty(len(rows), dtype=dtype)
        for k in dtype.names:
            out[k] = getattr(self, k)[rows]
        return out

    def set_owned(self, rec):
        """Replace the owned particles by the records ``rec`` (drops the ghosts)."""
        self.n, self.ng = 0, 0
        self.reserve(len(rec))
        self._put(0, rec)
        self.n = len(rec)

    def _put(self, start, rec, zero_rest=True):
        for k in rec.dtype.names:
            getattr(self, k)[start:start + len(rec)] = rec[k]
        if zero_rest:
            for k in self.record_dtype.names:
                if k not in rec.dtype.names:
                    getattr(self, k)[start:start + len(rec)] = 0

    def keep_owned(self, mask, arrivals):
        """Keep owned rows where ``mask`` and append ``arrivals`` (records); drops the ghosts."""
        n = self.n
        idx = np.flatnonzero(mask[:n])
        if len(idx) != n:
            for k in self.spec:
                a = getattr(self, k)
                a[:len(idx)] = a[idx]
        self.n, self.ng = len(idx), 0
        self.reserve(self.n + len(arrivals))
        self._put(self.n, arrivals)
        self.n += len(arrivals)

    def copy_ghosts(self, rows, shift):
        """Ghost rows n..n+len(rows)-1 as copies of owned rows ``rows`` (their ghost fields),
        positions shifted by ``shift`` (len(rows), 3): periodic images on one rank, the rows
        set_ghosts would get from the records of Migrator.ghosts."""
        k = len(rows)
        self.reserve(self.n + k)
        for f in GHOST_FIELDS:
            a = getattr(self, f)
            a[self.n:self.n + k] = a[rows]
        self.x[self.n:self.n + k] += shift
        self.ng = k

    def set_ghosts(self, rec):
        """Ghost rows n..n+len(rec)-1 from ghost records."""
        self.reserve(self.n + len(rec))
        self._put(self.n, rec, zero_rest=False)  # ghosts only have (and need) the ghost fields
        self.ng = len(rec)


# ----------------------------------------------------------------------------- scene groups

def _counts(group, diameters, fractions):
    """Particles per diameter class (largest remainder for count, rounding for volume_fraction)."""
    vol = math.pi / 6.0 * np.asarray(diameters) ** 3
    if group.count is not None:
        w = np.asarray(fractions) / vol
        share = group.count * w / w.sum()
        n = np.floor(share).astype(int)
        rest = group.count - n.sum()
        n[np.argsort(-(share - n), kind="stable")[:rest]] += 1
        return n
    lo, hi = np.asarray(group.region.min), np.asarray(group.region.max)
    total = group.volume_fraction * float(np.prod(hi - lo))
    return np.rint(total * np.asarray(fractions) / vol).astype(int)


def _lattice(lo, hi, rb, sizes, rng):
    """Regular cubic lattice with spacing of the largest bounding diameter (x fastest, z slowest);
    a particle smaller than the largest is displaced randomly within its site (seeded)."""
    a = 2.0 * rb.max() * (1.0 + 1e-6)
    r = rb.max()
    axes = [np.arange(lo[k] + r, hi[k] - r + 1e-12 * a, a) for k in range(3)]
    nsites = int(np.prod([len(x) for x in axes]))
    if nsites < len(sizes):
        raise ValueError(f"region {list(lo)}..{list(hi)} holds {nsites} lattice sites of spacing {a:g} m, "
                         f"{len(sizes)} particles requested")
    z, y, x = np.meshgrid(axes[2], axes[1], axes[0], indexing="ij")
    pts = np.stack([x.ravel(), y.ravel(), z.ravel()], axis=1)[:len(sizes)]
    # particles smaller than a site sit at a random place inside it (no aligned stacks)
    room = (r - rb)[:, None] * (1.0 - 1e-9)
    return pts + room * (2.0 * rng.random((len(sizes), 3)) - 1.0)


def _random(lo, hi, rb, rng, tries=2000):
    """Random sequential addition without overlap of the bounding spheres (rb in the given order)."""
    h = 2.0 * rb.max()
    cells = {}
    pts = np.empty((len(rb), 3))
    for i, r in enumerate(rb):
        span = hi - lo - 2 * r
        if np.any(span < 0):
            raise ValueError(f"particle of bounding radius {r:g} m does not fit the region {list(lo)}..{list(hi)}")
        cand = lo + r + rng.random((tries, 3)) * span
        for p in cand:
            c = tuple((p // h).astype(int))
            ok = True
            for dx in (-1, 0, 1):
                for dy in (-1, 0, 1):
                    for dz in (-1, 0, 1):
                        for j in cells.get((c[0] + dx, c[1] + dy, c[2] + dz), ()):
                            if np.sum((pts[j] - p) ** 2) < (rb[j] + r) ** 2:
                                ok = False
                                break
                        if not ok:
                            break
                    if not ok:
                        break
                if not ok:
                    break
            if ok:
                pts[i] = p
                cells.setdefault(c, []).append(i)
                break
        else:
            raise ValueError(f"random placement: could not place particle {i} of {len(rb)} without overlap "
                             f"after {tries} tries (lower the count/volume_fraction or use a larger region)")
    return pts


def random_quaternions(rng, n):
    """Uniformly distributed unit quaternions (w >= 0)."""
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return q * np.where(q[:, :1] < 0, -1.0, 1.0)


def generate(scene, shapes: ShapeTable):
    """All particles of the scene (every rank gets the same list): dict of arrays
    id, x, v, w, q, radius, mat, shape. Groups in order, then explicit particles; ids 0, 1, ...
    Placement: lattice (regular sites, sizes shuffled with the group's seed, smaller particles
    displaced randomly inside their site) or random (seeded
    random sequential addition, largest first, random orientation)."""
    P = scene.particles
    names = [m.name for m in P.materials]
    out = {k: [] for k in ("x", "v", "w", "q", "radius", "mat", "shape")}
    for g in P.groups:
        if g.shape == "sphere":
            st = 0
        elif g.shape == "tetrahedron":
            st = shapes.add(("tetrahedron",), tetrahedron_components())
        else:
            st = shapes.add(("clump", g.components), g.components)
        dia = g.psd.diameters if g.psd else (g.diameter,)
        frac = g.psd.mass_fractions if g.psd else (1.0,)
        n = _counts(g, dia, frac)
        rng = np.random.default_rng(g.seed)
        sizes = np.repeat(np.asarray(dia, float), n) / 2.0
        lo, hi = np.asarray(g.region.min, float), np.asarray(g.region.max, float)
        if g.placement == "lattice":
            sizes = sizes[rng.permutation(len(sizes))]
            x = _lattice(lo, hi, sizes * shapes.bound[st], sizes, rng)
            q = np.tile(shapes.frame[st], (len(sizes), 1))
        else:
            sizes = np.sort(sizes)[::-1]
            x = _random(lo, hi, sizes * shapes.bound[st], rng)
            q = random_quaternions(rng, len(sizes)) if st else np.tile(shapes.frame[st], (len(sizes), 1))
        k = len(sizes)
        out["x"].append(x)
        out["v"].append(np.zeros((k, 3)))
        out["w"].append(np.zeros((k, 3)))
        out["q"].append(q)
        out["radius"].append(sizes)
        out["mat"].append(np.full(k, names.index(g.material)))
        out["shape"].append(np.full(k, st))
    for p in P.particles:
        out["x"].append(np.array([p.position], float))
        out["v"].append(np.array([p.velocity], float))
        out["w"].append(np.array([p.angular_velocity], float))
        out["q"].append(np.array([[1.0, 0, 0, 0]]))
        out["radius"].append(np.array([p.diameter / 2.0]))
        out["mat"].append(np.array([names.index(p.material)]))
        out["shape"].append(np.array([0]))
    res = {k: (np.concatenate(v) if v else np.zeros((0,) + ((3,) if k in "xvw" else (4,) if k == "q" else ())))
           for k, v in out.items()}
    res["id"] = np.arange(len(res["radius"]), dtype=np.int64)
    return res
