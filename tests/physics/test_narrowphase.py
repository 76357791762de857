"""Narrow phase against independent references.

References (none shares code with the module under test):
* polyhedron-polyhedron / polyhedron-triangle depth and normal: qhull (scipy ConvexHull)
  of the Minkowski difference ``{a_i - b_j}``.  The penetration depth (minimum
  translational distance) is the distance from the origin to the nearest facet plane of
  that hull, and its outward facet normal is the A -> B direction.  This is exact up to
  round-off, so float64 agreement is asked to 1e-9 (bodies of size ~1; observed ~1e-15).
  float32 runs compare with the reference evaluated (in float64) on the float32-rounded
  world geometry: depth to 1e-5, normals to 1e-4 (observed 3e-7, a few ulp; the margin
  covers the amplification of round-off by the normalisation of near-parallel edge
  cross products, ~eps / sin(angle)).
* A brute-force check minimises ``max_A u.x - min_B u.x`` over 20k Fibonacci directions
  refined with Nelder-Mead: it can never go below the exact depth.
* sphere-polyhedron / sphere-triangle: trimesh's closest-point / signed-distance code and
  dense barycentric grids.
* contact point: containment in the plane-dilated intersection, exact centroids in
  symmetric configurations, and continuity along a sweep (zooming into the worst step).

Every polyhedron feature set is padded to the same ``PAD`` sizes and every batch to ``B``
pairs so that all tests share a handful of compilations (the file must stay < 60 s).
"""
import functools

import numpy as np
import pytest
import jax
import jax.numpy as jnp
import trimesh
from scipy.optimize import minimize
from scipy.spatial import ConvexHull
from scipy.spatial.transform import Rotation

from jaxbreak.physics import narrowphase as nph

CUBE = np.array([[x, y, z] for x in (-.5, .5) for y in (-.5, .5) for z in (-.5, .5)])
PAD = dict(max_vertices=24, max_faces=44, max_edges=66, max_edge_dirs=66, max_triangles=44)  # V <= 24 hulls
B = 40                     # batch size of every vmapped polyhedron call
I3 = np.eye(3)


# sat_full's float32 path is exercised by every triangle test (polyhedron_triangle uses it);
# polyhedron-polyhedron runs it in float64 only, to save two compilations.
METHODS = pytest.mark.parametrize("dtype,method", [("float32", "gauss"), ("float64", "gauss"),
                                                   ("float64", "full")])


def tol(dtype, f64, f32):
    return f64 if dtype == "float64" else f32


def blob(rng, n=22, axes=(1.0, 0.8, 0.6)):
    """Irregular convex point cloud (a jittered ellipsoid), like a Voronoi fragment."""
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return d * np.asarray(axes) * rng.uniform(0.75, 1.0, size=(n, 1))


def feats(v):
    return nph.polyhedron_features(v, **PAD)


def box(ext):
    return feats(CUBE * np.asarray(ext))


# ----------------------------------------------------------------------------- programs
# One compiled program per (function, dtype) serves all the tests of that function (XLA
# compiles dominate the run time): it evaluates the contact and its gradients.
def _two_cotangents(out):
    d, n, p = out
    return (jnp.ones((2,), d.dtype), jnp.stack([jnp.zeros_like(n), jnp.ones_like(n)]),
            jnp.stack([jnp.zeros_like(p), jnp.ones_like(p)]))


@functools.lru_cache(maxsize=None)
def _pp_prog(method):
    def one(fa, fb, ra, rb, ta, tb):
        def run(ta, tb, ra, rb):
            return nph.polyhedron_polyhedron(nph.transform_features(fa, ra, ta),
                                             nph.transform_features(fb, rb, tb), method=method)

        def total(*x):                 # the point code is shared by both methods: test it once
            d, n, p = run(*x)
            return d + jnp.sum(n) + (jnp.sum(p) if method == "gauss" else 0)

        wa, wb = nph.transform_features(fa, ra, ta), nph.transform_features(fb, rb, tb)
        out = (run(ta, tb, ra, rb), wa, wb,
               nph.polyhedron_polyhedron(wa, wb, method=method, contact_point="vertices")[2])
        return out + (jax.grad(lambda ta, tb: run(ta, tb, ra, rb)[0], (0, 1))(ta, tb),
                      jax.grad(total, (0, 1, 2, 3))(ta, tb, ra, rb))
    return jax.jit(jax.vmap(one))


class Pairs:
    """Body-frame features and poses of up to B pairs (padded to B by repeating pair 0)."""

    def __init__(self, fa, fb, ra, rb, ta, tb):
        self.n = len(fa)
        rep = lambda x: list(x) + [x[0]] * (B - len(x))
        stack = lambda fs: jax.tree_util.tree_map(jnp.asarray, nph.stack_features(rep(fs)))
        self.fa, self.fb = stack(fa), stack(fb)
        self.ra, self.rb, self.ta, self.tb = (np.stack(rep(x)).astype(float) for x in (ra, rb, ta, tb))

    def run(self, dtype, method="gauss", swap=False, tb=None):
        """Contact of every pair (``p_v``: the point with contact_point="vertices"),
        d depth / d(t_a, t_b) and the gradient of depth + sum(normal) (+ sum(point) for
        "gauss") w.r.t. (t_a, t_b, R_a, R_b)."""
        c = lambda x: jnp.asarray(x, dtype)
        tb = self.tb if tb is None else tb
        args = (self.fa, self.fb, c(self.ra), c(self.rb), c(self.ta), c(tb))
        if swap:
            args = (args[1], args[0], args[3], args[2], args[5], args[4])
        (d, n, p), wa, wb, p_v, (g_ta, g_tb), g_all = _pp_prog(method)(*args)
        return dict(d=np.asarray(d), n=np.asarray(n), p=np.asarray(p), p_v=np.asarray(p_v), wa=wa, wb=wb,
                    g_ta=np.asarray(g_ta), g_tb=np.asarray(g_tb), g_all=g_all)


def random_pairs(seed, sep=(0.4, 1.6), n=B):
    rng = np.random.default_rng(seed)
    fa, fb, ra, rb, ta, tb = [], [], [], [], [], []
    for _ in range(n):
        fa.append(feats(blob(rng)))
        fb.append(feats(blob(rng, 18, (0.9, 0.9, 0.5))))
        ra.append(Rotation.random(random_state=rng).as_matrix())
        rb.append(Rotation.random(random_state=rng).as_matrix())
        d = rng.normal(size=3)
        ta.append(rng.normal(size=3))
        tb.append(ta[-1] + d / np.linalg.norm(d) * rng.uniform(*sep))
    return Pairs(fa, fb, ra, rb, ta, tb)


@functools.lru_cache(maxsize=None)
def _pt_prog():
    def one(fb, rb, tb, tri):
        def run(tb, rb, tri):
            return nph.polyhedron_triangle(nph.transform_features(fb, rb, tb), tri)
        wb = nph.transform_features(fb, rb, tb)
        out = (run(tb, rb, tri), wb, nph.polyhedron_triangle(wb, tri, contact_point="vertices")[2])
        return out + (jax.grad(lambda *x: run(*x)[0], (0,))(tb, rb, tri),
                      jax.grad(lambda *x: sum(jnp.sum(y) for y in run(*x)), (0,))(tb, rb, tri))
    return jax.jit(jax.vmap(one))


def run_pt(fs, rots, trans, tris, dtype):
    """Triangle-particle contacts (<= B): depth, normal, point, world features,
    (d depth / d t_b,), (the gradient of depth + sum(normal) + sum(point) w.r.t. the
    particle's position t_b,), and the point with contact_point="vertices"."""
    rep = lambda x: list(x) + [x[0]] * (B - len(x))
    c = lambda x: jnp.asarray(np.stack(rep(x)), dtype)
    fb = jax.tree_util.tree_map(jnp.asarray, nph.stack_features(rep(fs)))
    res = _pt_prog()(fb, c(rots), c(trans), c(tris))
    (d, n, p), wb, p_v = res[:3]
    return (np.asarray(d), np.asarray(n), np.asarray(p), wb) + tuple(res[3:]) + (np.asarray(p_v),)


def take(batch, i):
    return {k: v[i] for k, v in batch.items()}


# ----------------------------------------------------------------------------- references
def ref_mtd(va, vb):
    """(depth, normal, margin to the next distinct facet) from qhull of A - B."""
    h = ConvexHull((va[:, None, :] - vb[None, :, :]).reshape(-1, 3))
    off = -h.equations[:, 3]
    order = np.argsort(off)
    n0 = h.equations[order[0], :3]
    others = [k for k in order[1:] if np.linalg.norm(h.equations[k, :3] - n0) > 1e-7]
    return off[order[0]], n0, off[others[0]] - off[order[0]]


def brute_depth(va, vb, n_dirs=20000):
    i = np.arange(n_dirs) + 0.5
    phi = np.arccos(1 - 2 * i / n_dirs)
    th = np.pi * (1 + 5 ** 0.5) * i
    u = np.stack([np.cos(th) * np.sin(phi), np.sin(th) * np.sin(phi), np.cos(phi)], 1)
    h = (va @ u.T).max(0) - (vb @ u.T).min(0)

    def f(x):
        w = np.array([np.cos(x[1]) * np.sin(x[0]), np.sin(x[1]) * np.sin(x[0]), np.cos(x[0])])
        return (va @ w).max() - (vb @ w).min()

    best = h.min()
    for k in np.argsort(h)[:4]:
        x0 = [np.arccos(np.clip(u[k, 2], -1, 1)), np.arctan2(u[k, 1], u[k, 0])]
        r = minimize(f, x0, method="Nelder-Mead", options=dict(xatol=1e-12, fatol=1e-14, maxiter=4000))
        best = min(best, r.fun)
    return best


def classify(normal, wa, wb):
    if np.min(np.linalg.norm(np.asarray(wa["face_normals"]) - normal, axis=1)) < 1e-5:
        return "face_a"
    if np.min(np.linalg.norm(np.asarray(wb["face_normals"]) + normal, axis=1)) < 1e-5:
        return "face_b"
    return "edge_edge"


def assert_finite(*trees):
    assert all(np.isfinite(np.asarray(x)).all() for x in jax.tree_util.tree_leaves(trees))


# ----------------------------------------------------------------------------- features
def test_features_cube_and_padding():
    f = nph.polyhedron_features(CUBE, max_vertices=10, max_faces=8, max_edges=14, max_edge_dirs=5,
                                max_triangles=13)
    assert f["vertex_mask"].sum() == 8 and f["face_mask"].sum() == 6
    assert f["edge_mask"].sum() == 12 and f["edge_dir_mask"].sum() == 3 and f["triangle_mask"].sum() == 12
    np.testing.assert_array_equal(f["vertices"][8:], f["vertices"][[0, 0]])
    np.testing.assert_array_equal(f["face_normals"][6:], f["face_normals"][[0, 0]])
    np.testing.assert_array_equal(f["edges"][12:], f["edges"][[0, 0]])
    np.testing.assert_allclose(np.sort(np.abs(f["face_normals"][:6]).sum(1)), np.ones(6))
    np.testing.assert_allclose(f["face_offsets"], 0.5)
    with pytest.raises(ValueError):
        nph.polyhedron_features(CUBE, max_faces=5)
    # coplanar extra points (face centres of the cube) do not add faces or edges
    g = nph.polyhedron_features(np.concatenate([CUBE, 0.5 * np.eye(3), -0.5 * np.eye(3)]))
    assert g["face_mask"].sum() == 6 and g["edge_mask"].sum() == 12


def test_features_random_hull_consistency():
    rng = np.random.default_rng(1)
    for _ in range(5):
        f = nph.polyhedron_features(blob(rng, 30))
        v, n, d = f["vertices"], f["face_normals"], f["face_offsets"]
        assert np.all(v @ n.T <= d + 1e-12)
        assert len(v) - len(f["edges"]) + len(n) == 2                      # Euler
        e = v[f["edges"][:, 1]] - v[f["edges"][:, 0]]
        for k in range(2):                                                 # edge lies in both faces
            nk = n[f["edge_faces"][:, k]]
            np.testing.assert_allclose(np.einsum("ij,ij->i", e, nk), 0, atol=1e-12)
            np.testing.assert_allclose(np.einsum("ij,ij->i", v[f["edges"][:, 0]], nk),
                                       d[f["edge_faces"][:, k]], atol=1e-12)
        dirs = f["edge_dirs"]                                              # unique, and cover every edge
        sines = np.linalg.norm(np.cross(dirs[:, None], dirs[None]), axis=2) + np.eye(len(dirs))
        assert sines.min() > 1e-9
        e_unit = e / np.linalg.norm(e, axis=1, keepdims=True)
        assert np.all(np.linalg.norm(np.cross(e_unit[:, None], dirs[None]), axis=2).min(1) < 1e-9)
        R, t = Rotation.random(random_state=rng).as_matrix(), rng.normal(size=3)
        w = nph.transform_features(f, jnp.asarray(R), jnp.asarray(t))
        np.testing.assert_allclose(np.asarray(w["vertices"]), v @ R.T + t, atol=1e-14)
        np.testing.assert_allclose(np.asarray(jnp.sum(w["face_normals"] * w["vertices"][:, None], -1)).max(0),
                                   np.asarray(w["face_offsets"]), atol=1e-12)
        w32 = jax.eval_shape(nph.transform_features, f, jnp.asarray(R, "float32"), jnp.asarray(t))
        assert all(w32[k].dtype == jnp.float32 for k in nph.FLOAT_KEYS)


# ----------------------------------------------------------------------------- spheres
def test_sphere_sphere(dtype):
    fn = jax.jit(nph.sphere_sphere)
    ca, cb = jnp.asarray([0.1, 0.2, 0.3], dtype), jnp.asarray([0.5, -0.1, 0.3], dtype)
    d, n, p = fn(ca, 0.3, cb, 0.4)
    t = tol(dtype, 1e-14, 1e-6)
    np.testing.assert_allclose([d, *n, *p], [0.2, 0.8, -0.6, 0, *(np.asarray(ca) + 0.2 * np.array([.8, -.6, 0]))],
                               atol=t)
    assert d.dtype == n.dtype == p.dtype == jnp.dtype(dtype)
    # coincident centres: finite values and gradients
    g = jax.jit(jax.grad(lambda c: sum(jnp.sum(x) for x in nph.sphere_sphere(ca, 0.3, c, 0.4))))(ca)
    d0, n0, _ = fn(ca, 0.3, ca, 0.4)
    assert_finite(g)
    np.testing.assert_allclose([d0, np.linalg.norm(n0)], [0.7, 1], atol=t)


@functools.lru_cache(maxsize=None)
def _st_prog():
    def one(c, r, tri):
        out, vjp = jax.vjp(lambda c: nph.sphere_triangle(c, r, tri), c)
        return out, jax.vmap(vjp)(_two_cotangents(out))[0]
    return jax.jit(jax.vmap(one))


def test_sphere_triangle_vs_trimesh_and_degenerate(dtype):
    rng = np.random.default_rng(2)
    tri = np.array([[0.0, 0, 0], [1.0, 0.1, 0], [0.3, 0.9, 0.2]])
    pts = rng.uniform(-1, 2, size=(400, 3))
    # degenerate triangles (collinear, a point) and centres on the triangle / its edges
    degen = [np.array([[0.0, 0, 0], [1, 0, 0], [2, 0, 0]]), np.zeros((3, 3)), tri]
    centres = [[0.5, 0.0, 0.0], [0.2, 0.2, 0.0], [0.0, 0, 0], [0.5, 0.3, 0.4], [0.4, 0.4, 0.0889]]
    cc = np.concatenate([pts, [c for _ in degen for c in centres]])
    tt = np.concatenate([np.repeat(tri[None], len(pts), 0), [t for t in degen for _ in centres]])
    r = np.full(len(cc), 0.5)
    (d, n, p), g_c = _st_prog()(*(jnp.asarray(x, dtype) for x in (cc, r, tt)))
    d, n, p = map(np.asarray, (d, n, p))
    assert_finite(d, n, p, g_c)
    cr, tr = np.asarray(jnp.asarray(cc, dtype), np.float64), np.asarray(jnp.asarray(tt, dtype), np.float64)
    m = len(pts)
    q = trimesh.triangles.closest_point(tr[:m], cr[:m])
    dist = np.linalg.norm(cr[:m] - q, axis=1)
    t = tol(dtype, 1e-12, 2e-6)
    np.testing.assert_allclose(d[:m], 0.5 - dist, atol=t)
    np.testing.assert_allclose(n[:m], (cr[:m] - q) / dist[:, None], atol=t * 10)
    np.testing.assert_allclose(p[:m], cr[:m] - n[:m] * (0.5 + dist[:, None]) / 2, atol=t * 10)
    np.testing.assert_allclose(g_c[:m, 0], -n[:m], atol=t * 10)          # d depth / d centre = -normal
    # the sample covers the face, edge and vertex regions
    nt = np.cross(tri[1] - tri[0], tri[2] - tri[0])
    at_vertex = np.min(np.linalg.norm(q[:, None] - tr[0][None], axis=2), 1) < 1e-6
    in_face = np.abs((cr[:m] - q) @ nt) > 0.999 * dist * np.linalg.norm(nt)
    assert at_vertex.sum() > 20 and in_face.sum() > 20 and (~at_vertex & ~in_face).sum() > 20
    # degenerate cases against a dense barycentric grid
    np.testing.assert_allclose(np.linalg.norm(n[m:], axis=1), 1, atol=1e-5)
    s = np.linspace(0, 1, 401)
    uu, vv = np.meshgrid(s, s)
    inside = uu + vv <= 1
    for k in range(m, len(cc)):
        e1, e2 = tr[k, 1] - tr[k, 0], tr[k, 2] - tr[k, 0]
        grid = tr[k, 0] + uu[inside, None] * e1 + vv[inside, None] * e2
        d_grid = 0.5 - np.min(np.linalg.norm(grid - cr[k], axis=1))
        h = (np.linalg.norm(e1) + np.linalg.norm(e2)) / 400      # a grid cell's extent
        # the grid points lie on the triangle: the exact distance is <= the grid's, by < h
        assert d_grid - 1e-6 <= d[k] <= d_grid + h + 1e-6


@functools.lru_cache(maxsize=None)
def _sp_prog():
    def one(c, r, verts, normals, offsets, tris):
        out, vjp = jax.vjp(lambda c, v: nph.sphere_polyhedron(c, r, v, normals, offsets, tris), c, verts)
        return out, jax.vmap(vjp)(_two_cotangents(out))
    return jax.jit(jax.vmap(one, (0, 0, None, None, None, None)))


def _sp(c, r, w):
    out, g = _sp_prog()(c, r, w["vertices"], w["face_normals"], w["face_offsets"], w["triangles"])
    return tuple(map(np.asarray, out)), g


def test_sphere_polyhedron_vs_trimesh(dtype):
    rng = np.random.default_rng(3)
    R, tr = Rotation.random(random_state=rng).as_matrix(), rng.normal(size=3)
    w = nph.transform_features(feats(blob(rng, 24)), jnp.asarray(R, dtype), jnp.asarray(tr, dtype))
    dirs = rng.normal(size=(300, 3))
    c = jnp.asarray(tr + dirs / np.linalg.norm(dirs, axis=1, keepdims=True) * rng.uniform(0, 1.6, (300, 1)), dtype)
    r = 0.4
    (d, n, p), (g_c, g_v) = _sp(c, jnp.full(300, r, dtype), w)
    assert_finite(g_c, g_v)
    v64 = np.asarray(w["vertices"], np.float64)
    mesh = trimesh.Trimesh(v64, np.asarray(w["triangles"])[np.asarray(w["triangle_mask"])], process=False)
    c64 = np.asarray(c, np.float64)
    q, dist, tid = trimesh.proximity.closest_point(mesh, c64)
    inside = mesh.contains(c64)
    sd = trimesh.proximity.signed_distance(mesh, c64)                      # > 0 inside
    t = tol(dtype, 1e-9, 1e-5)
    np.testing.assert_allclose(d, np.where(inside, r + sd, r - dist), atol=t)
    n_ref = np.where(inside[:, None], -mesh.face_normals[tid], (q - c64) / np.maximum(dist, 1e-300)[:, None])
    np.testing.assert_allclose(n, n_ref, atol=t * 100)
    np.testing.assert_allclose(p, c64 + n_ref * (r - 0.5 * d)[:, None], atol=t * 100)
    # coverage: inside, and outside closest to a vertex, an edge interior and a face interior
    near_v = np.min(np.linalg.norm(q[:, None] - v64[None], axis=2), 1) < 1e-9
    bary = trimesh.triangles.points_to_barycentric(mesh.triangles[tid], q)
    on_edge = (np.min(bary, 1) < 1e-9) & ~near_v
    out = ~inside
    assert inside.sum() > 20 and (out & near_v).sum() > 10 and (out & on_edge).sum() > 10
    assert (out & ~near_v & ~on_edge).sum() > 10
    # grad of depth w.r.t. the sphere centre is the normal (A -> B, the sphere is A)
    np.testing.assert_allclose(g_c[:, 0], n, atol=tol(dtype, 1e-9, 1e-4))


def test_sphere_polyhedron_degenerate_no_nan(dtype):
    w = nph.transform_features(feats(CUBE), jnp.eye(3, dtype=dtype), jnp.zeros(3, dtype))
    # centroid, on a face, on an edge, at a vertex, touching a face, edge region
    c = np.array([[0, 0, 0], [0.5, 0.1, 0.2], [0.5, 0.5, 0.1], [0.5, 0.5, 0.5], [0.9, 0, 0], [0.8, 0.8, 0]])
    r = np.array([0.3, 0.3, 0.3, 0.3, 0.4, 0.5])
    k = len(c)
    c, r = np.concatenate([c, np.repeat(c[:1], 300 - k, 0)]), np.concatenate([r, np.repeat(r[:1], 300 - k)])
    (d, n, p), g = _sp(jnp.asarray(c, dtype), jnp.asarray(r, dtype), w)
    assert_finite(d, n, p, g)
    t = tol(dtype, 1e-14, 1e-6)
    np.testing.assert_allclose(d[:k], [0.8, 0.3, 0.3, 0.3, 0, 0.5 - 0.3 * 2 ** 0.5], atol=t)
    np.testing.assert_allclose(n[4], [-1, 0, 0], atol=t)
    np.testing.assert_allclose(n[5], [-2 ** -0.5, -2 ** -0.5, 0], atol=t)


# ----------------------------------------------------------------------------- polyhedra
@METHODS
def test_polyhedron_polyhedron_vs_minkowski_hull(dtype, method):
    pairs = random_pairs(4)
    r, r_sw = pairs.run(dtype, method), pairs.run(dtype, method, swap=True)
    d, n, p = r["d"], r["n"], r["p"]
    t = tol(dtype, 1e-9, 1e-5)
    kinds, n_over = [], 0
    for i in range(B):
        a, b = take(r["wa"], i), take(r["wb"], i)
        va, vb = np.asarray(a["vertices"], np.float64), np.asarray(b["vertices"], np.float64)
        dr, nr, margin = ref_mtd(va, vb)
        # swapping A and B keeps the depth (and the normal flips, the point stays; below)
        np.testing.assert_allclose(r_sw["d"][i], d[i], atol=t)
        if dr > 0:
            n_over += 1
            np.testing.assert_allclose(d[i], dr, atol=t)
            if margin > 1e-3:                         # unique minimising facet
                np.testing.assert_allclose(n[i], nr, atol=tol(dtype, 1e-9, 1e-4))
                np.testing.assert_allclose(r_sw["n"][i], -nr, atol=tol(dtype, 1e-9, 1e-4))
                np.testing.assert_allclose(r_sw["p"][i], p[i], atol=tol(dtype, 1e-9, 1e-4))
            kinds.append(classify(n[i], a, b))
        else:
            # separated: negative, and -depth is a lower bound of the gap
            gap = np.min(np.linalg.norm(va[:, None] - vb[None], axis=2))
            assert d[i] < 0 and -d[i] <= gap + t
            if method == "gauss":                     # exactly the min over A - B's facets
                np.testing.assert_allclose(d[i], dr, atol=t)
            else:                                     # more (non-facet) axes: can only be lower
                assert d[i] <= dr + t
    assert n_over >= 20 and set(kinds) == {"face_a", "face_b", "edge_edge"}, (n_over, kinds)


def test_fast_face_sat_vs_brute_force_and_exact_depth():
    """``pairs.face_sat_contact`` (the scenes' and the benchmark's polyhedron contact):
    its depth is the brute-force minimum over the face normals of A and B of
    ``max_A u.x - min_B u.x`` (all vertices projected, in numpy: the module skips A's own
    projections by using face offsets); it never undercuts the exact depth (qhull of A - B)
    and equals it when the exact axis is a face normal (vertex-face, face-face); swapping A
    and B keeps the depth and flips the normal; separated pairs give a negative depth."""
    from jaxbreak.physics.pair_geometry import face_sat_contact

    pairs = random_pairs(4)
    world = jax.jit(jax.vmap(lambda fa, fb, ra, rb, ta, tb: (
        nph.transform_features(fa, ra, ta), nph.transform_features(fb, rb, tb))))
    wa, wb = world(pairs.fa, pairs.fb, *(jnp.asarray(x) for x in (pairs.ra, pairs.rb, pairs.ta, pairs.tb)))
    fast = jax.jit(jax.vmap(face_sat_contact))
    (d, n, p), (d_sw, n_sw, _) = fast(wa, wb), fast(wb, wa)
    kinds = set()
    for i in range(B):
        a, b = take(wa, i), take(wb, i)
        va, vb = np.asarray(a["vertices"]), np.asarray(b["vertices"])
        axes = np.concatenate([np.asarray(a["face_normals"]), -np.asarray(b["face_normals"])])
        brute = np.min(np.max(va @ axes.T, 0) - np.min(vb @ axes.T, 0))
        np.testing.assert_allclose(d[i], brute, atol=1e-12)
        np.testing.assert_allclose(d_sw[i], d[i], atol=1e-12)
        np.testing.assert_allclose(n_sw[i], -np.asarray(n[i]), atol=1e-12)
        assert abs(np.linalg.norm(n[i]) - 1) < 1e-12 and np.all(np.isfinite(p[i]))
        dr, nr, margin = ref_mtd(va, vb)
        if dr > 0:
            assert d[i] >= dr - 1e-12
            kind = classify(nr, a, b)
            kinds.add(kind)
            if kind != "edge_edge":
                np.testing.assert_allclose(d[i], dr, atol=1e-9)
        else:
            assert d[i] < 0
    assert {"face_a", "face_b"} <= kinds


def test_polyhedron_polyhedron_brute_force_directions():
    r = random_pairs(5, sep=(0.4, 1.0)).run("float64")
    for i in range(6):
        va, vb = np.asarray(r["wa"]["vertices"][i]), np.asarray(r["wb"]["vertices"][i])
        br = brute_depth(va, vb)
        # brute force over directions can only approach the exact minimum from above
        assert r["d"][i] <= br + 1e-12 and br - r["d"][i] < 1e-6
        np.testing.assert_allclose((va @ r["n"][i]).max() - (vb @ r["n"][i]).min(), r["d"][i], atol=1e-12)


def _canonical_cases():
    """(feat_a, R_a, t_a, feat_b, R_b, t_b, expected [depth, normal, point], None = any)."""
    cube, plate = box([1, 1, 1]), box([10, 10, 1])
    bar_x, bar_y = box([4, 1, 1]), box([1, 4, 1])
    R_v = Rotation.from_rotvec(np.array([1, -1, 0]) / 2 ** 0.5 * np.arctan(2 ** 0.5)).as_matrix()
    h = 3 ** 0.5 / 2                                # the rotated cube stands on a vertex
    Rx = Rotation.from_rotvec([np.pi / 4, 0, 0]).as_matrix()
    Ry = Rotation.from_rotvec([0, np.pi / 4, 0]).as_matrix()
    gap = 2 * 2 ** -0.5 - 0.1
    z = [0, 0, 0]
    return [
        # aligned equal cubes 0.2 deep: point = centre of the overlap slab
        (cube, I3, z, cube, I3, [0, 0, 0.8], [0.2, 0, 0, 1, 0, 0, 0.4]),
        # small cube on a big plate, off-centre: point under the small cube, on the plate's
        # surface (the mid plane of the dilated layer [0.45, 0.55])
        (plate, I3, z, cube, I3, [3, -2, 0.95], [0.05, 0, 0, 1, 3, -2, 0.5]),
        # crossed bars: face-face with no vertex inside the other body
        (bar_x, I3, [0.1, 0.2, 0], bar_y, I3, [0.1, 0.2, 0.9], [0.1, 0, 0, 1, 0.1, 0.2, 0.45]),
        # vertex into a face, 0.1 deep: the overlap is a tetrahedron symmetric about the tip
        (cube, I3, z, cube, R_v, [0.05, 0.1, 0.5 + h - 0.1], [0.1, 0, 0, 1, 0.05, 0.1, None]),
        # edge-edge: ridges of two 45-degree rotated cubes crossing, 0.1 deep
        (cube, Rx, z, cube, Ry, [0, 0, gap], [0.1, 0, 0, 1, 0, 0, gap / 2]),
        # identical coincident cubes: every edge pair parallel
        (cube, I3, z, cube, I3, z, [1, None, None, None, 0, 0, 0]),
        # exactly touching faces
        (cube, I3, z, cube, I3, [0.3, 0.2, 1], [0, 0, 0, 1, None, None, None]),
    ]


@METHODS
def test_polyhedron_polyhedron_canonical(dtype, method):
    """Face-face, vertex-face and edge-edge cases with known answers; parallel edges."""
    cases = _canonical_cases()
    fa, ra, ta, fb, rb, tb = zip(*[c[:6] for c in cases])
    r = Pairs(fa, fb, ra, rb, ta, tb).run(dtype, method)
    got = np.concatenate([r["d"][:, None], r["n"], r["p"]], 1)
    t = tol(dtype, 1e-12, 1e-5)
    for k, c in enumerate(cases):
        want = np.array([np.nan if x is None else x for x in c[6]], float)
        ok = ~np.isnan(want)
        np.testing.assert_allclose(got[k][ok], want[ok], atol=t, err_msg=str(k))
    assert_finite(got, r["g_all"], r["p_v"])
    assert 0.3 - t <= r["p"][3, 2] <= 0.6 + t                     # tip case: inside the dilated layer
    # contact_point="vertices": the slab centre, the small cube's bottom face, the tip
    # vertex; the crossed bars and the edge-edge case fall back to the support midpoints
    want_v = [[0, 0, 0.4], [3, -2, 0.45], [0.1, 0.2, 0.45], [0.05, 0.1, 0.4], [0, 0, cases[4][5][2] / 2]]
    np.testing.assert_allclose(r["p_v"][:5], want_v, atol=t)


def test_contact_point_inside_dilated_intersection(dtype):
    r = random_pairs(6, sep=(0.8, 1.6)).run(dtype)
    d, p = r["d"], r["p"]
    t = tol(dtype, 1e-9, 1e-4)
    hits = np.nonzero(d > 0)[0]
    assert len(hits) >= 15
    for i in hits:
        for f in (take(r["wa"], i), take(r["wb"], i)):
            s = np.asarray(f["face_normals"], np.float64) @ p[i].astype(np.float64) \
                - np.asarray(f["face_offsets"], np.float64)
            assert s.max() <= d[i] + t


def test_contact_point_continuous_along_sweep():
    """Sweep B through A and zoom five times into the worst step: for a continuous point
    the jump shrinks with the step (a discontinuity would keep its size)."""
    rng = np.random.default_rng(7)
    fa, fb = feats(blob(rng)), feats(blob(rng, 18, (0.9, 0.9, 0.5)))
    ra, rb = Rotation.random(random_state=rng).as_matrix(), Rotation.random(random_state=rng).as_matrix()
    start, direction = np.array([1.7, -0.3, 0.2]), np.array([-1.0, 0.15, -0.05])
    pairs = Pairs([fa] * B, [fb] * B, [ra] * B, [rb] * B, [np.zeros(3)] * B, [start] * B)
    s = np.linspace(0.0, 1.3, B)
    r = pairs.run("float64", tb=start + s[:, None] * direction)
    ok = (r["d"][:-1] > 0.05) & (r["d"][1:] > 0.05)               # away from the first touch
    assert ok.sum() > B / 2
    jump = np.where(ok, np.linalg.norm(np.diff(r["p"], axis=0), axis=1), 0)
    first = jump.max()
    for _ in range(5):
        k = int(np.argmax(jump))
        s = np.linspace(s[k], s[k + 1], B)
        r = pairs.run("float64", tb=start + s[:, None] * direction)
        jump = np.linalg.norm(np.diff(r["p"], axis=0), axis=1)
    assert jump.max() < 1e-5 * first, (jump.max(), first)


def test_gradients_envelope_and_no_nan(dtype):
    """d depth / d t_B = -normal, d depth / d t_A = +normal (envelope theorem); gradients
    of depth + normal + point against central differences; finite values and gradients
    (w.r.t. positions and rotations) for coincident, touching, vertex-touching and
    parallel-edge cube pairs."""
    rng = np.random.default_rng(8)
    cube = box([1, 1, 1])
    fa, fb, ra, rb, ta, tb = [], [], [], [], [], []
    for _ in range(32):
        fa.append(feats(blob(rng)))
        fb.append(feats(blob(rng, 18, (0.9, 0.9, 0.5))))
        ra.append(Rotation.random(random_state=rng).as_matrix())
        rb.append(Rotation.random(random_state=rng).as_matrix())
        v = rng.normal(size=3)
        ta.append(np.zeros(3))
        tb.append(v / np.linalg.norm(v) * rng.uniform(0.5, 1.1))
    Rq = Rotation.from_rotvec([0, 0, np.pi / 2]).as_matrix()      # 90-degree turn: parallel again
    degenerate = [([0, 0, 0], I3), ([0, 0, 1], I3), ([1, 1, 1], I3), ([0.3, 0, 0.5], I3),
                  ([0, 0, 0.999999], I3), ([1e-9, 0, 0], I3), ([0.5, 0.5, 0], I3), ([0.2, 0, 1.0], Rq)]
    for t, R in degenerate:
        fa.append(cube)
        fb.append(cube)
        ra.append(I3)
        rb.append(R)
        ta.append(np.zeros(3))
        tb.append(np.asarray(t, float))
    pairs = Pairs(fa, fb, ra, rb, ta, tb)
    for method in ("gauss", "full") if dtype == "float64" else ("gauss",):
        r = pairs.run(dtype, method)
        assert_finite(r["d"], r["n"], r["p"], r["g_ta"], r["g_tb"], r["g_all"])
        checked = 0
        for i in range(32):
            va = np.asarray(r["wa"]["vertices"][i], np.float64)
            vb = np.asarray(r["wb"]["vertices"][i], np.float64)
            if ref_mtd(va, vb)[2] > 1e-3:
                checked += 1
                np.testing.assert_allclose(r["g_tb"][i], -r["n"][i], atol=tol(dtype, 1e-12, 1e-5))
                np.testing.assert_allclose(r["g_ta"][i], r["n"][i], atol=tol(dtype, 1e-12, 1e-5))
        assert checked >= 20
        np.testing.assert_allclose(r["d"][32:], [1, 0, 0, 0.5, 1e-6, 1, 0.5, 0], atol=tol(dtype, 1e-12, 1e-6))
    if dtype == "float64":
        # the AD gradient of depth + sum(normal) + sum(point) (point: piecewise smooth) matches
        # central differences along random directions (error ~ h^2 + eps/h ~ 1e-10)
        u = np.random.default_rng(9).normal(size=(B, 3))
        h = 1e-6
        f = lambda q: q["d"] + q["n"].sum(1) + q["p"].sum(1)
        fd = (f(pairs.run(dtype, tb=pairs.tb + h * u)) - f(pairs.run(dtype, tb=pairs.tb - h * u))) / (2 * h)
        ad = np.sum(np.asarray(pairs.run(dtype)["g_all"][1]) * u, 1)
        np.testing.assert_allclose(ad[:32], fd[:32], atol=1e-6)


def test_separating_along_normal(dtype):
    """Translating B by (depth + margin) * normal separates (particle-particle and
    particle-triangle), which checks the orientation of every normal kind."""
    pairs = random_pairs(9, sep=(0.6, 1.4))
    r = pairs.run(dtype)
    d, n = r["d"], r["n"]
    m = 1e-3
    d2 = pairs.run(dtype, tb=pairs.tb + (np.maximum(d, 0) + m)[:, None] * n)["d"]
    assert (d > 0).sum() > 20 and np.all(d2[d > 0] <= 0)
    base = np.array([[-3.0, -3, 0.1], [3, -3, 0], [0, 3.5, -0.1]])
    tris = list(base[None] + pairs.tb[:, None, :])               # through the particle's centre
    fs, rs = [take(jax.tree_util.tree_map(np.asarray, pairs.fb), i) for i in range(B)], list(pairs.rb)
    dt, nt = run_pt(fs, rs, list(pairs.tb), tris, dtype)[:2]
    dt2 = run_pt(fs, rs, list(pairs.tb + (dt + m)[:, None] * nt), tris, dtype)[0]
    assert np.all(dt > 0) and np.all(dt2 <= 0)


# ----------------------------------------------------------------------------- triangles
def test_polyhedron_triangle_vs_minkowski_hull(dtype):
    rng = np.random.default_rng(10)
    fs, rots, trans, tris = [], [], [], []
    for _ in range(B):
        fs.append(feats(blob(rng, 20, (0.6, 0.5, 0.4))))
        rots.append(Rotation.random(random_state=rng).as_matrix())
        tri = rng.uniform(-1, 1, size=(3, 3))
        tris.append(tri)
        trans.append(tri.mean(0) + rng.normal(size=3) * 0.4)
    d, n, p, wb, g_depth, g_all, _ = run_pt(fs, rots, trans, tris, dtype)
    assert_finite(g_depth, g_all)
    t = tol(dtype, 1e-9, 1e-5)
    kinds, n_over = set(), 0
    for i in range(B):
        vt = np.asarray(jnp.asarray(tris[i], dtype), np.float64)
        vb = np.asarray(wb["vertices"][i], np.float64)
        dr, nr, margin = ref_mtd(vt, vb)
        if dr <= 0:
            assert d[i] <= t
            continue
        n_over += 1
        np.testing.assert_allclose(d[i], dr, atol=t)
        if margin > 1e-3:
            np.testing.assert_allclose(n[i], nr, atol=tol(dtype, 1e-9, 1e-4))
            np.testing.assert_allclose(g_depth[0][i], -n[i], atol=tol(dtype, 1e-9, 1e-4))  # envelope
        nt = np.cross(vt[1] - vt[0], vt[2] - vt[0])
        nt /= np.linalg.norm(nt)
        if abs(abs(n[i] @ nt) - 1) < 1e-5:
            kinds.add("triangle_face")
        elif np.min(np.linalg.norm(np.asarray(wb["face_normals"][i]) + n[i], axis=1)) < 1e-5:
            kinds.add("particle_face")
        else:
            kinds.add("edge_edge")
        # point: inside the particle dilated by the depth
        s = np.asarray(wb["face_normals"][i], np.float64) @ p[i] - np.asarray(wb["face_offsets"][i])
        assert s.max() <= d[i] + t * 10
    assert n_over >= 20 and kinds == {"triangle_face", "particle_face", "edge_edge"}


def test_polyhedron_triangle_flat_and_degenerate(dtype):
    cube = box([1, 1, 1])
    big = np.array([[-5.0, -5, 0], [5, -5, 0], [0, 5, 0]])
    tris = [big, big[::-1],                                            # resting 0.1 deep, both windings
            big,                                                       # touching, coplanar faces
            np.array([[0.0, 0, 0], [1, 0, 0], [2, 0, 0]]),             # collinear
            np.zeros((3, 3)),                                          # a point
            np.array([[0.5, 0.5, 0.5], [2, 0.5, 0.5], [0.5, 2, 0.5]])]  # vertex on a corner
    pos = [[0.2, 0.1, 0.4], [0.2, 0.1, 0.4], [0.2, 0.1, 0.5], [0, 0, 0.3], [0, 0, 0.3], [0, 0, 0]]
    k = len(tris)
    d, n, p, _, g_depth, g_all, p_v = run_pt([cube] * k, [I3] * k, pos, tris, dtype)
    assert_finite(d, n, p, g_depth, g_all, p_v)
    t = tol(dtype, 1e-12, 1e-5)
    # resting cube: normal +z (two-sided: same for both windings), point on the wall plane
    for i in (0, 1):
        np.testing.assert_allclose([d[i], *n[i], *p[i]], [0.1, 0, 0, 1, 0.2, 0.1, 0.0], atol=t)
        np.testing.assert_allclose(p_v[i], [0.2, 0.1, -0.1], atol=t)   # "vertices": the bottom face
    np.testing.assert_allclose([d[2], *n[2]], [0, 0, 0, 1], atol=t)


def test_polyhedron_plane(dtype):
    cube = nph.polyhedron_features(CUBE, max_vertices=12)
    R = Rotation.from_rotvec([0.3, -0.2, 0.1]).as_matrix()
    w = nph.transform_features(cube, jnp.asarray(R, dtype), jnp.asarray([0, 0, 0.4], dtype))
    v = np.asarray(w["vertices"], np.float64)
    nrm = jnp.asarray([0.0, 0, 1], dtype)
    fn = jax.jit(nph.polyhedron_plane)
    d, n, p = fn(w["vertices"], nrm, 0.0, w["vertex_mask"])
    pen = np.maximum(-v[:8, 2], 0)
    np.testing.assert_allclose(d, (-v[:, 2]).max(), atol=tol(dtype, 1e-14, 1e-6))
    np.testing.assert_allclose(p, (pen[:, None] * v[:8]).sum(0) / pen.sum(), atol=tol(dtype, 1e-12, 1e-5))
    np.testing.assert_allclose(n, [0, 0, 1])
    # not touching: negative depth, the deepest vertex, finite gradients
    d, n, p = fn(w["vertices"], nrm, -2.0, w["vertex_mask"])
    g = jax.jit(jax.grad(lambda x: sum(jnp.sum(y) for y in nph.polyhedron_plane(x, nrm, -2.0))))(w["vertices"])
    assert d < 0 and np.isclose(p[2], v[:, 2].min())
    assert_finite(g)


# ----------------------------------------------------------------------------- jit / vmap
@pytest.mark.slow
def test_jit_vmap_match_eager():
    """Eager (op by op) == the jit+vmap programs used above, for polyhedra and spheres.
    (An eager polyhedron evaluation compiles every primitive separately, ~4 s, so it is
    done for polyhedron_polyhedron only; polyhedron_triangle shares its code paths.)"""
    r = random_pairs(11).run("float64")
    for i in range(3):
        for x, y in zip(nph.polyhedron_polyhedron(take(r["wa"], i), take(r["wb"], i)), (r["d"], r["n"], r["p"])):
            np.testing.assert_allclose(x, y[i], rtol=1e-12, atol=1e-12)
    c = jnp.asarray([[0.3, 0.1, 0.0], [2.0, 0, 0]])
    rad = jnp.asarray([0.5, 0.6])
    tri = jnp.asarray([[-1.0, -1, 0], [1.5, -1, 0.2], [0, 1.5, -0.1]])
    tri_b = jnp.stack([tri, tri + 0.1])
    for f, args in ((nph.sphere_sphere, (c, rad, c[::-1], rad[::-1] + 0.1)), (nph.sphere_triangle, (c, rad, tri_b))):
        out = jax.jit(jax.vmap(f))(*args)
        for i in range(2):
            for x, y in zip(f(*(a[i] for a in args)), out):
                np.testing.assert_allclose(x, y[i], rtol=1e-12, atol=1e-12)
