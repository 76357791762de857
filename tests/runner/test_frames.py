"""Frames on a clock (simulate(frame_every=...)): a frame exactly every F steps whatever the
chunk length, each equal to the state of an independent run of that many steps."""
import numpy as np
import pytest

from jaxbreak.runner import chunk_lengths, run_steps, simulate
from jaxbreak.world import materials as mat
from jaxbreak.world.scene import Effects, Scene
from jaxbreak.world.shapes import sphere
from jaxbreak.world.walls import plane


@pytest.mark.parametrize("every,chunk", [(12, 7), (7, 7), (5, 20), (1000, 3), (97, 10)])
def test_chunk_lengths_split_an_interval_evenly(every, chunk):
    lengths = chunk_lengths(every, chunk)
    assert sum(lengths) == every and max(lengths) <= chunk and len(set(lengths)) <= 2
    assert len(lengths) == -(-every // chunk) and max(lengths) - min(lengths) <= 1


@pytest.mark.slow
def test_frames_every_f_steps_are_the_states_of_runs_of_that_length():
    scene = Scene(shapes=[sphere(0.02)], materials=[mat.SINTER, mat.STEEL], interactions=mat.SHATTER_INTERACTIONS,
                  walls=[plane([0, 0, 0], [0, 0, 1], material=1)], effects=Effects(gravity=True, walls=True),
                  stiffness=1e6, dt=2e-5)
    # one sphere resting on the plate (contact forces), one falling onto it during the run
    state = scene.make_state(capacity=2, position=[[0, 0, 0.0099], [0.1, 0, 0.0102]], velocity=[[0, 0, 0], [0, 0, -1.0]])
    res = simulate(scene, state, 50, chunk_steps=7, frame_every=12, progress=False)
    steps = [0, 12, 24, 36, 48, 50]
    assert np.allclose(res.frames["time"], np.array(steps) * scene.dt, rtol=1e-5, atol=0)
    cfg, params = scene.step_config(), scene.params()
    ref, by_step = state, {}
    for n in range(1, 51):                               # brute force: one step at a time (one compile)
        ref = run_steps(cfg, params, ref, 1)[0]
        by_step[n] = ref
    for k, n in enumerate(steps[1:], 1):
        assert np.allclose(res.frames["position"][k], np.asarray(by_step[n].position), rtol=0, atol=1e-7)
        assert np.allclose(res.frames["velocity"][k], np.asarray(by_step[n].velocity), rtol=1e-5, atol=1e-6)
    z = res.frames["position"][:, 1, 2]
    assert np.all(np.diff(z) != 0) and z.min() < 0.0102 - 1e-4    # the second one hits the plate and bounces
    with pytest.raises(ValueError, match="frame_every"):
        simulate(scene, state, 10, frame_every=0)
    with pytest.raises(ValueError, match="sample_every or frame_every"):
        simulate(scene, state, 10, frame_every=2, sample_every=2)


def test_scenes_and_command_line_take_frame_every_in_seconds(tmp_path, capsys):
    from jaxbreak.cli.main import build_parser, main
    from jaxbreak.scenes.chute import ChuteOptions
    from jaxbreak.scenes.impact25 import ImpactOptions, frame_options
    from jaxbreak.scenes.shatter import ShatterOptions

    assert frame_options(1e-3, 5e-6, 1000) == {"frame_every": 200}
    assert frame_options(None, 5e-6, 1000) == {"sample_every": 1000}
    assert frame_options(1e-9, 5e-6) == {"frame_every": 1}
    for options in (ImpactOptions, ShatterOptions, ChuteOptions):
        assert options().frame_every is None
        with pytest.raises(ValueError, match="frame_every"):
            options(frame_every=-0.1)
    args = build_parser().parse_args(["chute", "--frame-every", "0.01"])
    assert args.frame_every == 0.01
    assert main(["shatter", "--frame-every", "0", "--out", str(tmp_path / "s.h5"), "--png", str(tmp_path / "s.png")]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "frame_every" in err and not list(tmp_path.iterdir())
