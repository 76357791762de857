"""The paper's standard transfer chute (§6, Fig. 12, Tables 3-5): a belt conveyor at
1.5 m/s discharges into a cuboid chute with a baffle plate at the rear wall, onto a lower
belt 1.6 m below; sinter mix of 25, 40 and 50 mm particles with the PSD of Table 5.

Geometry is generated as triangle meshes with trimesh (:func:`chute_geometry`) and can be
replaced by the user's own STL files (``walls_stl``).  The feed is a train of particles
laid on the upper belt upstream of the head pulley at the requested mass flow; the belt
carries it into the chute, so no particle insertion is needed during the run.
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np

from jaxbreak.core.files import check_outputs
from jaxbreak.world import materials as mat
from jaxbreak.io.plots import snapshot3d_png
from jaxbreak.world.scene import Effects, Scene
from jaxbreak.world.shapes import sphere, uv_sphere
from jaxbreak.runner import simulate
from jaxbreak.world.walls import mesh_walls, rectangle

__all__ = ["ChuteOptions", "chute_geometry", "chute_scene", "run_chute", "TABLE5_CHUTE"]

#: Table 5, chute column: mass fractions of the 31.5-50 mm mix by size [mm] (16-25, 25-40, 40-50)
#: represented by 25, 40 and 50 mm particles.
TABLE5_CHUTE = {0.025: 0.182, 0.040: 0.703, 0.050: 0.115}


@dataclasses.dataclass(frozen=True)
class ChuteOptions:
    mass_flow: float = 10.0           # kg/s fed by the upper belt
    duration: float = 1.0             # simulated time [s]
    belt_speed: float = 1.5           # m/s (both belts)
    drop_height: float = 1.6          # upper belt surface above the lower belt [m]
    shape: str = "sphere"             # sphere | uvsphere
    resolution: int = 8
    stiffness: float = 1e6
    dt: float | None = None
    dtype: str = "float32"
    seed: int = 0
    walls_stl: tuple = ()             # the user's own chute meshes (replace the generated ones)
    exact_polyhedra: bool = False
    chunk_steps: int = 2000
    frame_every: float | None = None  # [s] a frame (result file, VTK) on this clock; None: one per chunk

    def __post_init__(self):
        from jaxbreak.scenes.impact25 import _check_frame_every

        _check_frame_every(self.frame_every)
        for name in ("mass_flow", "duration", "belt_speed", "drop_height", "stiffness"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a positive number, got {v!r}")
        if self.shape not in ("sphere", "uvsphere"):
            raise ValueError(f"shape must be 'sphere' or 'uvsphere', got {self.shape!r}")


def chute_geometry(drop_height=1.6, width=0.7, depth=0.6, baffle_angle_deg=35.0):
    """Triangle meshes of the chute (x = conveying direction, z up; the head pulley at x = 0,
    the upper belt surface at z = drop_height): front wall below the belt, rear wall with
    an inclined baffle plate where the material stream hits it, two side walls.  Returns a
    list of trimesh objects whose triangle normals face the inside of the chute."""
    import trimesh

    top, bottom = drop_height + 0.4, 0.35
    y0, y1 = -width / 2, width / 2

    def quad(a, b, c, d):     # counter-clockwise seen from the side the normal points to
        return trimesh.Trimesh([a, b, c, d], [[0, 1, 2], [0, 2, 3]], process=False)

    front = quad([-0.05, y1, bottom], [-0.05, y0, bottom], [-0.05, y0, drop_height - 0.1], [-0.05, y1, drop_height - 0.1])
    rear = quad([depth, y0, bottom], [depth, y1, bottom], [depth, y1, top], [depth, y0, top])
    side_a = quad([-0.05, y0, bottom], [depth, y0, bottom], [depth, y0, top], [-0.05, y0, top])
    side_b = quad([depth, y1, bottom], [-0.05, y1, bottom], [-0.05, y1, top], [depth, y1, top])
    # baffle: from the rear wall at z = drop_height - 0.1 down-forwards, normal up-front
    ang = math.radians(baffle_angle_deg)
    length = 0.35
    zb = drop_height - 0.1
    xb = depth - length * math.cos(ang)
    baffle = quad([xb, y0, zb - length * math.sin(ang)], [depth, y0, zb], [depth, y1, zb], [xb, y1, zb - length * math.sin(ang)])
    inside = np.array([depth / 2, 0.0, 0.5 * (top + bottom)])
    meshes = {"front": front, "rear": rear, "side_a": side_a, "side_b": side_b, "baffle": baffle}
    for m in meshes.values():      # wind every plate so that its normal faces the chute's inside
        if np.dot(m.face_normals[0], inside - m.vertices[0]) < 0:
            m.faces = m.faces[:, ::-1]
    return meshes


def chute_scene(opts: ChuteOptions):
    belt = mat.CONVEYOR_BELT
    sinter, steel = mat.SINTER_CONVEYING, mat.STEEL_CONVEYING
    materials = [sinter, steel, belt]
    shapes = [(sphere(d, name=f"{int(d * 1000)}mm") if opts.shape == "sphere" else
               uv_sphere(d, opts.resolution, name=f"{int(d * 1000)}mm")) for d in TABLE5_CHUTE]
    walls = []
    if opts.walls_stl:
        for path in opts.walls_stl:
            walls += mesh_walls(path, material=1)
    else:
        for name, m in chute_geometry(opts.drop_height).items():
            walls += mesh_walls(m, material=1, name=name)
    h, v = opts.drop_height, opts.belt_speed
    feed_length = v * opts.duration + 0.5
    walls += [
        rectangle([-feed_length / 2, 0, h], [0, 0, 1], [1, 0, 0], (feed_length / 2 + 0.01, 0.35), material=2,
                  velocity=[v, 0, 0], name="upper belt"),
        rectangle([1.0, 0, 0.0], [0, 0, 1], [1, 0, 0], (1.6, 0.6), material=2, velocity=[v, 0, 0], name="lower belt"),
        rectangle([-feed_length / 2, -0.35, h + 0.15], [0, 1, 0], [1, 0, 0], (feed_length / 2, 0.15), material=1,
                  name="skirt y-"),
        rectangle([-feed_length / 2, 0.35, h + 0.15], [0, -1, 0], [1, 0, 0], (feed_length / 2, 0.15), material=1,
                  name="skirt y+"),
    ]
    kwargs = dict(shapes=shapes, materials=materials, interactions=mat.CONVEYING_INTERACTIONS, walls=walls,
                  effects=Effects(gravity=True, walls=True, particle_contact=True, friction=True, rolling_friction=True),
                  law="hooke", stiffness=opts.stiffness, dtype=opts.dtype, exact_polyhedra=opts.exact_polyhedra,
                  domain=((-feed_length - 0.5, -1.0, -0.5), (3.5, 1.0, h + 1.5)))
    from jaxbreak.scenes.impact25 import auto_dt

    return Scene(dt=auto_dt(kwargs, opts.dt), **kwargs)


def feed_train(opts: ChuteOptions, shapes, rng):
    """Particle centres, shape ids of the feed on the upper belt (upstream of x = 0)."""
    diam = np.array(list(TABLE5_CHUTE))
    frac = np.array(list(TABLE5_CHUTE.values()))
    masses = np.array([s.mass(mat.SINTER_CONVEYING.density) for s in shapes])
    total = opts.mass_flow * opts.duration
    # number of particles per size so that the mass fractions follow Table 5
    from jaxbreak.core.validation import check_memory

    check_memory(f"mass_flow x duration = {total:g} kg of feed", float(np.sum(np.maximum(1, total * frac / masses))))
    counts = np.maximum(1, np.round(total * frac / masses)).astype(int)
    ids = rng.permutation(np.repeat(np.arange(len(diam)), counts))
    length = opts.belt_speed * opts.duration
    lanes = 5
    per_lane = math.ceil(len(ids) / lanes)
    xs = -0.05 - np.arange(per_lane) * (length / per_lane)
    pos, out_ids = [], []
    for k, sid in enumerate(ids):
        lane, slot = k % lanes, k // lanes
        y = (lane - (lanes - 1) / 2) * 0.12
        r = diam[sid] / 2
        pos.append([xs[slot] + rng.uniform(-0.01, 0.01), y + rng.uniform(-0.01, 0.01), opts.drop_height + r + 0.002])
        out_ids.append(sid)
    return np.array(pos), np.array(out_ids)


def run_chute(opts: ChuteOptions, *, output: str | None = None, png: str | None = None, progress=None,
              vtk: str | None = None) -> dict:
    """Run the chute; ``output``: HDF5 result file, ``png``: snapshot, ``vtk``: folder for a
    ParaView time series (:func:`jaxbreak.io.vtk.write_vtk`, a frame per chunk)."""
    check_outputs({"output": output, "png": png})   # before any work
    scene = chute_scene(opts)
    rng = np.random.default_rng(opts.seed)
    pos, sid = feed_train(opts, scene.shapes, rng)
    state = scene.make_state(capacity=len(pos), position=pos, shape_id=sid, velocity=[opts.belt_speed, 0, 0],
                             seed=opts.seed)
    n_steps = int(math.ceil(opts.duration / scene.dt))
    from jaxbreak.scenes.impact25 import frame_options

    res = simulate(scene, state, n_steps, chunk_steps=opts.chunk_steps, progress=progress,
                   **frame_options(opts.frame_every, scene.dt, opts.chunk_steps))
    final = res.state
    p = np.asarray(final.position)
    m = np.asarray(final.mass, np.float64)
    on_lower = p[:, 2] < 0.3
    summary = {"scene": "chute", "n_particles": int(len(pos)), "mass_kg": float(m.sum()),
               "mass_flow_kg_s": opts.mass_flow, "duration_s": opts.duration, "dt_s": scene.dt, "steps": n_steps,
               "shape": opts.shape, "dtype": opts.dtype,
               "psd_feed_mass_fractions": {f"{int(d * 1000)} mm": float(m[sid == k].sum() / m.sum())
                                           for k, d in enumerate(TABLE5_CHUTE)},
               "psd_target_mass_fractions": {f"{int(d * 1000)} mm": f for d, f in TABLE5_CHUTE.items()},
               "mass_on_lower_belt_kg": float(m[on_lower].sum()),
               "kinetic_energy_final_J": float(res.records["kinetic_energy"][-1]),
               "n_walls": len(scene.walls), "patterns_s": 0.0, "compile_s": res.timings["compile_s"],
               "run_s": res.timings["run_s"]}
    if output is not None:
        from jaxbreak.io.results import write_result
        write_result(output, res, summary=summary, scene=scene)
    if png is not None:   # 3-D: particles as their polyhedra by size class, with the plate and walls
        from jaxbreak.io.geometry import scene_geometry
        snapshot3d_png(png, scene_geometry(scene), final.position, final.orientation, final.shape_id, final.alive,
                       title=f"chute t = {float(final.time):.2f} s")
    if vtk is not None:
        from jaxbreak.io.geometry import scene_geometry
        from jaxbreak.io.vtk import write_vtk_runs
        write_vtk_runs(vtk, res.frames, scene_geometry(scene), final=res.state)
    summary["_result"] = res
    return summary
