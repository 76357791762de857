"""Yade throughput on the jaxbreak peer-benchmark scene (see README.md in this folder).

Run inside Yade (Debian package ``yade``, binary ``/usr/bin/yade``):

    yade -n -j1 -x benchmarks/peers/yade_bench.py --shape sphere --n 8000 --steps 2000 --warmup 200
    yade -n -j1 -x benchmarks/peers/yade_bench.py --shape poly24 --n 1000 --steps 500
    yade -n -j1 -x benchmarks/peers/yade_bench.py --shape uv578  --n 125  --steps 200

``-j T`` is the number of OpenMP threads.  Prints one line ``YADE_BENCH_JSON {...}`` with
``particle_steps_per_s = N * steps / wall time of O.run(steps, wait=True)`` (after the
warm-up steps).  ``--verify`` instead runs two head-on collisions (particle-floor and
particle-particle) for spheres and prints the measured restitution coefficients.

Shapes:
  sphere  Yade spheres, ViscElMat linear spring-dashpot (Law2_ScGeom_ViscElPhys_Basic):
          k_n = 1e7 N/m, k_t = 2/7 k_n, e = 0.75 (particles) / 0.43 (walls), mu = 0.62.
  poly24  Yade Polyhedra (CGAL): convex hull of 24 random points on a 40 mm sphere.
  uv578   Yade Polyhedra: trimesh.creation.uv_sphere(radius=0.02, count=[18, 18]) vertices
          (578 vertices, regenerated here without trimesh, identical vertex set).
  Polyhedra use Yade's standard polyhedral contact law, Law2_PolyhedraGeom_PolyhedraPhys_Volumetric
  (F_n = k_V * overlap volume, linear tangential spring k_t, Coulomb mu; no viscous damping).
"""
import argparse
import json
import math
import os
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(sys.argv[0] if sys.argv and sys.argv[0].endswith(".py") else __file__))
sys.path.insert(0, HERE)
import liggghts_bench as scene_def  # noqa: E402  (the scene generator shared by all peers)

from yade import O, utils, polyhedra_utils  # noqa: E402
from yade import (ForceResetter, InsertionSortCollider, InteractionLoop, NewtonIntegrator,  # noqa: E402
                  Bo1_Sphere_Aabb, Bo1_Wall_Aabb, Bo1_Polyhedra_Aabb, Ig2_Sphere_Sphere_ScGeom,
                  Ig2_Wall_Sphere_ScGeom, Ig2_Polyhedra_Polyhedra_PolyhedraGeom,
                  Ig2_Wall_Polyhedra_PolyhedraGeom, Ip2_ViscElMat_ViscElMat_ViscElPhys,
                  Ip2_PolyhedraMat_PolyhedraMat_PolyhedraPhys, Law2_ScGeom_ViscElPhys_Basic,
                  Law2_PolyhedraGeom_PolyhedraPhys_Volumetric, ViscElMat, PolyhedraMat, MatchMaker,
                  Vector3, Quaternion)
import yade.config  # noqa: E402

R = scene_def.RADIUS
SHAPE_SEED = 24


# ---------------------------------------------------------------- shapes
def poly24_vertices(seed: int = SHAPE_SEED) -> np.ndarray:
    """24 points uniform on the sphere of diameter 40 mm (all are hull vertices)."""
    p = np.random.default_rng(seed).normal(size=(24, 3))
    return R * p / np.linalg.norm(p, axis=1, keepdims=True)


def uv578_vertices() -> np.ndarray:
    """Vertex set of trimesh.creation.uv_sphere(radius=0.02, count=[18, 18]).

    trimesh makes count even and doubles the azimuthal count (-> 18 polar x 36 azimuthal
    samples) and merges the pole/seam duplicates: 16 rings x 36 + 2 poles = 578 vertices.
    (Checked against trimesh 5.2.4: identical set to 2e-17 m.)
    """
    th = np.linspace(0.0, np.pi, 18)[1:-1]
    ph = np.arange(36) * 2.0 * np.pi / 36
    ring = np.stack([np.outer(np.sin(th), np.cos(ph)), np.outer(np.sin(th), np.sin(ph)),
                     np.outer(np.cos(th), np.ones_like(ph))], axis=-1).reshape(-1, 3)
    return R * np.vstack([[0.0, 0.0, 1.0], ring, [0.0, 0.0, -1.0]])


def random_quaternions(n: int, seed: int) -> np.ndarray:
    """Uniform random unit quaternions (w, x, y, z), Shoemake's method."""
    u1, u2, u3 = np.random.default_rng(seed).uniform(size=(3, n))
    a, b = np.sqrt(1 - u1), np.sqrt(u1)
    return np.stack([b * np.cos(2 * np.pi * u3), a * np.sin(2 * np.pi * u2),
                     a * np.cos(2 * np.pi * u2), b * np.sin(2 * np.pi * u3)], axis=1)


# ---------------------------------------------------------------- contact parameters
def restitution_no_tension(zeta: float) -> float:
    """Restitution of a linear spring-dashpot contact whose force is clamped at >= 0.

    Dimensionless x'' = -x - 2 zeta x', x(0) = 0, x'(0) = 1: the contact ends when the force
    x + 2 zeta x' reaches 0 (tan(s t) = -2 zeta s / (1 - 2 zeta^2), s = sqrt(1 - zeta^2));
    e = -x'(t*).  Valid for zeta < 1/sqrt(2).
    """
    s = math.sqrt(1.0 - zeta * zeta)
    phi = math.pi - math.atan2(2.0 * zeta * s, 1.0 - 2.0 * zeta * zeta)
    return -math.exp(-zeta * phi / s) * (math.cos(phi) - zeta * math.sin(phi) / s)


def zeta_no_tension(e: float) -> float:
    """Damping ratio giving restitution e when the normal force may not pull (bisection)."""
    lo, hi = 0.0, 1.0 / math.sqrt(2.0) - 1e-12
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if restitution_no_tension(mid) > e else (lo, mid)
    return 0.5 * (lo + hi)


def viscel_matchmakers(pm: int, wm: int):
    """(tc, en, et) MatchMakers giving k_n = 1e7 N/m for both pair kinds and the scene's e.

    Yade's Ip2_ViscElMat_ViscElMat_ViscElPhys (Pournin form) sets
    k_n = m_R (pi^2 + ln^2 en) / tc^2, c_n = -2 m_R ln(en) / tc (k_s, c_s the same times 2/7
    with et) with m_R = m1 m2 / (m1 + m2), and for a sphere against a massless wall it takes
    m_wall = m_sphere, i.e. m_R = m/2 (measured), while the true effective mass against a
    fixed wall is m.  Law2_ScGeom_ViscElPhys_Basic clamps the normal force at >= 0 (no
    tension), so the dashpot that gives restitution e has the damping ratio
    zeta_nt(e) (see :func:`zeta_no_tension`), not -ln e / sqrt(ln^2 e + pi^2).  We want
    c_n = 2 zeta_nt(e) sqrt(k_n m_true); Yade computes c_n = 2 zeta(en) sqrt(k_n m_R), so we
    pass the en whose linear damping ratio is zeta_nt(e) sqrt(m_true / m_R) and the tc that
    then gives k_n = 1e7.  et = en keeps k_s = 2/7 k_n exactly (c_s is then 2/7 c_n).
    """
    m_r = scene_def.MASS / 2.0

    def tc_for(en):
        le = math.log(en)
        return math.sqrt(m_r * (math.pi**2 + le * le) / scene_def.KN)

    def e_from_zeta(z):
        return math.exp(-math.pi * z / math.sqrt(1.0 - z * z))

    z_pp, z_pw = zeta_no_tension(scene_def.E_PART), zeta_no_tension(scene_def.E_WALL)
    en_pp = e_from_zeta(z_pp * 1.0)                 # m_true = m/2 = m_R
    en_pw = e_from_zeta(z_pw * math.sqrt(2.0))      # m_true = m = 2 m_R
    tc = MatchMaker(matches=((pm, pm, tc_for(en_pp)), (pm, wm, tc_for(en_pw))))
    en = MatchMaker(matches=((pm, pm, en_pp), (pm, wm, en_pw)))
    et = MatchMaker(matches=((pm, pm, en_pp), (pm, wm, en_pw)))
    return tc, en, et, {"zeta_nt_pp": z_pp, "zeta_nt_pw": z_pw, "tc_pp": tc_for(en_pp),
                        "tc_pw": tc_for(en_pw), "en_yade_pp": en_pp, "en_yade_pw": en_pw}


# Volumetric stiffness of the polyhedral law, chosen so that the lens-shaped overlap of two
# 40 mm spheres (V = pi R d^2 / 2) gives the Hooke force k_n d at the Hooke peak overlap of
# a 1 m/s particle-particle impact (d_c = 1 m/s * sqrt(m_eff / k_n), m_eff = m/2).
D_CHAR = 1.0 * math.sqrt(scene_def.MASS / 2.0 / scene_def.KN)
K_VOL = 2.0 * scene_def.KN / (math.pi * R * D_CHAR)


# ---------------------------------------------------------------- scene
def build(shape: str, n: int, verlet: float | None):
    O.reset()
    sc = scene_def.make_scene(n)
    side = float(sc["L"])
    mu_angle = math.atan(scene_def.MU)
    info = {}
    if shape == "sphere":
        pm = O.materials.append(ViscElMat(frictionAngle=mu_angle, density=scene_def.DENSITY, label="particle"))
        wm = O.materials.append(ViscElMat(frictionAngle=mu_angle, density=scene_def.DENSITY, label="wall"))
        ip2 = Ip2_ViscElMat_ViscElMat_ViscElPhys()
        ip2.tc, ip2.en, ip2.et, info = viscel_matchmakers(pm, wm)
        bodies = [utils.sphere(tuple(p), R, material=pm) for p in sc["pos"].tolist()]
        bo1 = [Bo1_Sphere_Aabb(), Bo1_Wall_Aabb()]
        loop = InteractionLoop([Ig2_Sphere_Sphere_ScGeom(), Ig2_Wall_Sphere_ScGeom()], [ip2],
                               [Law2_ScGeom_ViscElPhys_Basic()])
        wall_mat = wm
    else:
        verts = poly24_vertices() if shape == "poly24" else uv578_vertices()
        # young: Ip2 takes k_V = harmonic mean of the two youngs (= young/2 for equal ones);
        # k_s = poisson * k_V [N/m] (Yade's law uses it as a linear tangential spring).
        pmat = PolyhedraMat(young=2.0 * K_VOL, poisson=scene_def.KT / K_VOL, frictionAngle=mu_angle,
                            density=scene_def.DENSITY, label="particle")
        O.materials.append(pmat)
        wall_mat = pmat
        quats = random_quaternions(n, seed=SHAPE_SEED + 1)
        vv = [Vector3(*v) for v in verts.tolist()]
        bodies = []
        for p, q in zip(sc["pos"].tolist(), quats.tolist()):
            b = polyhedra_utils.polyhedra(pmat, v=vv)
            b.state.pos = Vector3(*p)
            b.state.ori = Quaternion(q[0], q[1], q[2], q[3]) * b.state.ori
            bodies.append(b)
        bo1 = [Bo1_Polyhedra_Aabb(), Bo1_Wall_Aabb()]
        loop = InteractionLoop([Ig2_Polyhedra_Polyhedra_PolyhedraGeom(), Ig2_Wall_Polyhedra_PolyhedraGeom()],
                               [Ip2_PolyhedraMat_PolyhedraMat_PolyhedraPhys()],
                               [Law2_PolyhedraGeom_PolyhedraPhys_Volumetric()])
        info = {"vertices": len(verts), "k_volumetric_N_per_m3": K_VOL, "k_t_N_per_m": scene_def.KT,
                "mass_kg": bodies[0].state.mass, "sphere_mass_kg": scene_def.MASS}
    ids = O.bodies.append(bodies)
    for i, v in zip(ids, sc["vel"].tolist()):
        O.bodies[i].state.vel = Vector3(*v)
    # floor z = 0 and walls x, y in {0, L}; sense: the side the particles are on.
    O.bodies.append([utils.wall(0.0, axis=2, sense=1, material=wall_mat),
                     utils.wall(0.0, axis=0, sense=1, material=wall_mat),
                     utils.wall(side, axis=0, sense=-1, material=wall_mat),
                     utils.wall(0.0, axis=1, sense=1, material=wall_mat),
                     utils.wall(side, axis=1, sense=-1, material=wall_mat)])
    collider = InsertionSortCollider(bo1)
    if verlet is not None:
        collider.verletDist = verlet
    O.engines = [ForceResetter(), collider, loop,
                 NewtonIntegrator(gravity=(0, 0, -scene_def.GRAVITY), damping=0.0)]
    O.dt = scene_def.DT
    return ids, info, collider


def verify() -> dict:
    """Head-on sphere-floor (1 m/s) and sphere-sphere (+-0.5 m/s) collisions, no gravity,
    at the benchmark dt and at dt = 2e-7 s (the continuum limit)."""
    out = {}
    for dt in (scene_def.DT, 2e-7):
        O.reset()
        mu_angle = math.atan(scene_def.MU)
        pm = O.materials.append(ViscElMat(frictionAngle=mu_angle, density=scene_def.DENSITY))
        wm = O.materials.append(ViscElMat(frictionAngle=mu_angle, density=scene_def.DENSITY))
        ip2 = Ip2_ViscElMat_ViscElMat_ViscElPhys()
        ip2.tc, ip2.en, ip2.et, info = viscel_matchmakers(pm, wm)
        a = O.bodies.append(utils.sphere((0.2, 0.2, R + 1e-4), R, material=pm))
        b = O.bodies.append(utils.sphere((0.5, 0.5, 0.5), R, material=pm))
        c = O.bodies.append(utils.sphere((0.5 + 2 * R + 1e-4, 0.5, 0.5), R, material=pm))
        w = O.bodies.append(utils.wall(0.0, axis=2, sense=1, material=wm))
        O.bodies[a].state.vel = (0, 0, -1)
        O.bodies[b].state.vel = (0.5, 0, 0)
        O.bodies[c].state.vel = (-0.5, 0, 0)
        O.engines = [ForceResetter(), InsertionSortCollider([Bo1_Sphere_Aabb(), Bo1_Wall_Aabb()]),
                     InteractionLoop([Ig2_Sphere_Sphere_ScGeom(), Ig2_Wall_Sphere_ScGeom()], [ip2],
                                     [Law2_ScGeom_ViscElPhys_Basic()]),
                     NewtonIntegrator(gravity=(0, 0, 0), damping=0.0)]
        O.dt = dt
        phys = {}
        for _ in range(int(round(1e-3 / dt))):
            O.step()
            for i in O.interactions:
                if i.isReal:
                    phys["wall" if w in (i.id1, i.id2) else "particle"] = {
                        "kn": i.phys.kn, "cn": i.phys.cn, "ks": i.phys.ks, "cs": i.phys.cs,
                        "tan_friction": i.phys.tangensOfFrictionAngle}
        out[f"dt={dt:g}"] = {"e_wall": O.bodies[a].state.vel[2] / 1.0,
                             "e_particle": (O.bodies[c].state.vel[0] - O.bodies[b].state.vel[0]) / 1.0}
        out["phys"], out["matchmaker"] = phys, info
    return out


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--shape", choices=["sphere", "poly24", "uv578"], default="sphere")
    ap.add_argument("--n", type=int, default=8000)
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--warmup", type=int, default=200)
    ap.add_argument("--verlet", type=float, default=None,
                    help="InsertionSortCollider.verletDist [m] (default 2 mm = half the LIGGGHTS skin: "
                         "the same 44 mm pair-detection distance; Yade default would be -0.5 = 10 mm)")
    ap.add_argument("--verify", action="store_true")
    args = ap.parse_args(sys.argv[1:])
    if args.verify:
        print("YADE_BENCH_JSON " + json.dumps(verify()), flush=True)
        return 0
    verlet = args.verlet if args.verlet is not None else 0.1 * R
    t0 = time.perf_counter()
    ids, info, collider = build(args.shape, args.n, verlet)
    build_s = time.perf_counter() - t0
    O.run(args.warmup, True)
    t0 = time.perf_counter()
    O.run(args.steps, True)
    wall = time.perf_counter() - t0
    zmin = min(O.bodies[i].state.pos[2] for i in ids)
    if args.shape == "sphere":
        touching = sum(1 for i in O.interactions if i.isReal and i.geom.penetrationDepth > 0)
    else:
        touching = sum(1 for i in O.interactions if i.isReal and i.geom.penetrationVolume > 0)
    res = {
        "code": "yade", "shape": args.shape, "n": args.n, "steps": args.steps, "warmup_steps": args.warmup,
        "threads": O.numThreads, "mpi_ranks": 1, "wall_s": wall, "build_s": build_s,
        "particle_steps_per_s": args.n * args.steps / wall,
        "contacts_end": touching, "real_interactions_end": O.interactions.countReal(),
        "interactions_end": len(O.interactions), "kinetic_energy_end_J": utils.kineticEnergy(),
        "verlet_dist_m": collider.verletDist, "z_min_end": zmin,
        "version": f"Yade {yade.config.version} (Debian package yade)", "info": info,
    }
    print("YADE_BENCH_JSON " + json.dumps(res), flush=True)
    return 0


main()
