"""End-to-end tests of `fbfm eval` and the commands' flags on tiny CPU checkpoints (sweeps and predict:
test_apps_sweep.py, a file of its own so that the two halves run on separate test workers).

The checkpoints are untrained tiny models with random output heads: these
tests check the protocol's invariants and the commands' behaviour, not numbers.
"""

import dataclasses
import pathlib
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fbfm_jax.apps import cli, wiring
from fbfm_jax.apps import eval as ev
from fbfm_jax.apps import methods as M
from tests.helpers import app_checkpoints, eval_config, save_random_checkpoint


@pytest.fixture(scope="module")
def ckpts(tmp_path_factory):
    return app_checkpoints(tmp_path_factory.mktemp("ckpts"))


_cfg = eval_config


@pytest.fixture(scope="module")
def push_eval(ckpts, tmp_path_factory):
    """The default small evaluation (NONE, RTC, FBFM on push / joint), run once for the tests that read it."""
    cfg = _cfg(ckpts, tmp_path_factory.mktemp("push_eval"))
    return cfg, ev.run(cfg)


def test_eval_invariants(push_eval):
    cfg, record = push_eval
    rows = {r["method"]: r for r in record["rows"]}
    # NONE: no correction at all. RTC: an action residual, which in a joint model also moves the
    # state coordinates through the reciprocal cross block J_AZ. FBFM: state and action residuals.
    assert rows["none"]["correction_a"] == 0.0 and rows["none"]["correction_z"] == 0.0
    assert rows["rtc"]["correction_a"] > 0.0 and rows["fbfm"]["correction_z"] > 0.0
    # Guided prefixes follow the committed actions far more closely.
    assert rows["rtc"]["prefix_error"] < 0.2 * rows["none"]["prefix_error"]
    assert rows["fbfm"]["prefix_error"] < 0.5 * rows["none"]["prefix_error"]
    assert all(r["promotion_mismatches"] == 0 and r["feedback_rejected"] == 0 for r in rows.values())
    assert "vs_rtc_p" in rows["fbfm"] and "vs_none_p" in rows["fbfm"]
    for suffix in (".json", ".csv", ".png"):
        assert (pathlib.Path(cfg.out) / f"eval{suffix}").is_file()


def test_paired_modes_start_from_identical_states(ckpts):
    cell = wiring.load_cell("push", "joint", checkpoints=ckpts, num_steps=4, min_execution=8)
    rows = [M.method_params(m, 16, delay=8, execution=8, kp=1.0, p_z=1.0, p_a=1.0, beta=10.0)
            for m in ("none", "rtc", "fbfm")]
    params = jax.tree.map(lambda *x: jnp.repeat(jnp.stack(x), 2, 0), *rows)
    keys = jnp.tile(ev.episode_keys(0, "push", 2), (3, 1))
    _, res = jax.jit(wiring.program(cell, keep=True))(cell.ckpt.params, params, keys)
    z0 = np.asarray(res.log.z[:, 0])
    np.testing.assert_array_equal(z0[0:2], z0[2:4])
    np.testing.assert_array_equal(z0[0:2], z0[4:6])
    # The first wave is awaited in every mode: the first 8 executed steps coincide.
    np.testing.assert_array_equal(np.asarray(res.log.z[0:2, :9]), np.asarray(res.log.z[4:6, :9]))


def test_eval_resumes_finished_chunks(ckpts, tmp_path, monkeypatch):
    cfg = _cfg(ckpts, tmp_path, methods=("none", "rtc", "fbfm"), episodes=4, batch=2, archs=("stagewise",))
    first = ev.run(cfg)
    rows = {r["method"]: r for r in first["rows"]}
    # Stage-wise RTC guides only the action flow: its state flow is never corrected.
    assert rows["rtc"]["correction_z"] == 0.0 and rows["fbfm"]["correction_z"] > 0.0

    def refuse(*args, **kwargs):
        raise AssertionError("a finished chunk was recomputed")

    monkeypatch.setattr(ev.Runner, "__call__", refuse)
    second = ev.run(cfg)
    assert [r["successes"] for r in first["rows"]] == [r["successes"] for r in second["rows"]]
    # The record says how much was read back: nothing the first time, all 3 methods x 4 episodes after.
    assert first["cells"]["push/stagewise"]["reused_episodes"] == 0
    assert second["cells"]["push/stagewise"]["reused_episodes"] == 12
    # The same checkpoints at another path (a clone elsewhere) still resume: they are keyed by content.
    moved = shutil.copytree(ckpts, tmp_path / "moved_ckpts")
    # ... and so does the same output directory spelled differently.
    third = ev.run(dataclasses.replace(cfg, checkpoints=str(moved), out=f"{tmp_path}/./"))
    assert [r["successes"] for r in first["rows"]] == [r["successes"] for r in third["rows"]]
    with pytest.raises(ValueError, match="different configuration"):
        ev.run(dataclasses.replace(cfg, kp=2.0))
    # A retrained (here: re-initialised) checkpoint is a different configuration.
    save_random_checkpoint(moved, "push", "stagewise", seed=1)
    with pytest.raises(ValueError, match="different configuration"):
        ev.run(dataclasses.replace(cfg, checkpoints=str(moved)))
    # The store is keyed by the attention layout the models trace on the backend: "tokens" (the CPU's) adds
    # no key, so stores made before the layout was one resume; heads-first (a GPU's) is keyed, so a "tokens"
    # store is not continued heads-first.
    from models import layers
    for backend, key in (("cpu", None), ("gpu", "heads")):
        monkeypatch.setattr(layers.jax, "default_backend", lambda b=backend: b)
        assert ev.resume_key(cfg).get("attention") == key
        assert "kernels" not in ev.resume_key(cfg)


def test_eval_records_the_attention_layout(push_eval):
    _, record = push_eval
    import jax

    from models.layers import attention_layout
    assert record["attention"] == attention_layout("auto") == {"gpu": "heads"}.get(jax.default_backend(), "tokens")


@pytest.mark.parametrize(
    "argv, message",
    [
        (["eval", "--delay", "-1"], "--delay: an integer >= 0; got -1"),
        (["eval", "--tasks", "juggle"], "--tasks: one of push, ball_stop, push_sequence; got juggle"),
        (["eval", "--methods", "magic"],
         "--methods: one of sync, none, rtc, rtc_exp, bid, fbfm, fbfm_exp, rtc_told, fbfm_untold, fbfm_own_context; "
         "got magic"),
        (["eval", "--disturb", "sometimes"], "--disturb: 'default', 'off' or 'key=number,...'"),
        (["eval", "--beta", "0"], "--beta: a finite number > 0; got 0.0"),
        (["eval", "--kp", "inf"], "--kp: a finite number; got inf"),
        (["sweep", "--param", "kp", "--values", "0.1", "-1"],
         "--values: finite numbers > 0 for kp (a log axis); got -1"),
        (["sweep", "--param", "gamma"],
         "--param: one of kp, p_z, beta, delay, encoder_stride, rho, clip, ki, kd, num_steps, temperature; got gamma"),
        (["sweep", "--param", "num_steps", "--values", "2", "0"],
         "--values: integers in [1, 1000] for num_steps (solver steps per chunk); got 0"),
        (["sweep", "--param", "num_steps", "--values", "2.5"], "--values: integers in [1, 1000] for num_steps"),
        (["sweep", "--param", "num_steps", "--values", "1001"], "--values: integers in [1, 1000] for num_steps"),
        (["sweep", "--param", "num_steps", "--bisect", "3"],
         "--bisect: 0 with --param num_steps (a static shape, each value its own compile: list the values in "
         "--values); got 3"),
        (["sweep", "--action-steps", "-1"], "--action-steps: an integer in [0, 1000]; got -1"),
        (["sweep", "--bisect", "3", "--lo", "1", "--hi", "0.1"], "--hi: a finite number > 1.0 (above --lo); got 0.1"),
        (["predict", "--coverage", "-2"], "--coverage: an integer >= 0; got -2"),
        (["eval", "--clock", "async"], "--clock: one of lockstep, uniform, block; got async"),
        (["predict", "--clock", "async"], "--clock: one of lockstep, uniform, block; got async"),
        (["eval", "--clock-stages", "action"], "--clock-stages: one of both, state; got action"),
        (["eval", "--clock-stages", "state"], "--clock-stages: 'both' unless --archs includes stagewise"),
        (["sweep", "--clock-stages", "state"], "--clock-stages: 'both' unless --arch is stagewise"),
        (["eval", "--encoder-stride", "-1"], "--encoder-stride: an integer >= 0; got -1"),
        (["eval", "--temperature", "-0.5"], "--temperature: a finite number in [0, 10.0]; got -0.5"),
        (["sweep", "--param", "temperature", "--values", "0", "11"],
         "--values: numbers in [0, 10.0] for temperature (the initial noise's scale); got 11"),
        (["sweep", "--param", "encoder_stride", "--values", "1.5"],
         "--values: integers >= 0 for encoder_stride; got 1.5"),
        (["eval", "--p-z", "-1"], "--p-z: 1, rms, l1 or a finite number > 0; got -1"),
        (["eval", "--disturb", "goal_radius=abc"], "the value of 'goal_radius' is no number; got goal_radius=abc"),
        (["eval", "--tasks", "ball_collision"], "--tasks: one of push, ball_stop, push_sequence; got ball_collision"),
        (["sweep", "--task", "ball_collision"], "--task: one of push, ball_stop, push_sequence; got ball_collision"),
        (["eval", "--name", "../escape"], "--name: a plain name"),
        # checked before any demonstrations are generated (a missing .npz would fail otherwise)
        (["train", "--arch", "foo", "--data", "/nonexistent/demos.npz"],
         "--arch: must be one of ('joint', 'stagewise', 'world'); got 'foo'"),
        (["train", "--task", "ball_collision", "--arch", "joint", "--data", "/nonexistent/demos.npz"],
         "(scenes without an agent, ball_collision, take --arch world); got 'ball_collision'"),
    ],
)
def test_invalid_flags_exit_with_a_clear_message(argv, message, capsys):
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert message in err and err.startswith(f"fbfm {argv[0]}: error: --") and err.count("\n") == 1


def test_flags_the_checkpoint_rejects_are_named_and_leave_no_store(ckpts, tmp_path, capsys):
    """Delay and execution are checked against the checkpoint's chunk length (16 for the tiny models)
    before a store is written, so the corrected rerun of the same --name is not refused."""
    common = ["--checkpoints", str(ckpts), "--out", str(tmp_path / "out"), "--no-progress", "--name", "n"]
    cases = [
        (["eval", "--delay", "9"], "--delay: an integer in [0, 8] for the 16-action chunks of push/joint"),
        (["eval", "--delay", "4", "--execution", "13"],
         "--execution: 0 (s = delay) or an integer in [max(delay, 1), H - delay] = [4, 12] for the 16-action chunks "
         "of push/joint with delay 4; got 13"),
        (["eval", "--archs", "stagewise", "--delay", "0", "--execution", "17"], "= [1, 16] for the 16-action chunks "
                                                                                "of push/stagewise with delay 0"),
        (["sweep", "--param", "delay", "--values", "4", "9"], "--delay: an integer in [0, 8]"),
        (["eval", "--encoder-stride", "17"], "--encoder-stride: an integer in [0, 16] for the 16-action chunks of "
                                             "push/joint; got 17"),
        (["sweep", "--param", "encoder_stride", "--values", "0", "20"], "--encoder-stride: an integer in [0, 16]"),
    ]
    for argv, message in cases:
        assert cli.main(argv + common) == 2
        assert message in " ".join(capsys.readouterr().err.split())
    assert not (tmp_path / "out").exists()


def test_unknown_checkpoint_is_explained(tmp_path, capsys):
    assert cli.main(["eval", "--checkpoints", str(tmp_path), "--no-progress", "--out", str(tmp_path)]) == 2
    assert "fbfm train --task push --arch joint" in " ".join(capsys.readouterr().err.split())


def test_clock_stages_flag_reaches_stagewise_cells_and_keys_only_when_set(ckpts):
    cfg = _cfg(ckpts, "unused", archs=("joint", "stagewise"), clock_stages="state")
    assert ev.load_eval_cell(cfg, "push", "stagewise").spec.clock_stages == "state"
    assert ev.load_eval_cell(cfg, "push", "joint").spec.clock_stages == "both"  # one flow takes the clock
    # The flags added after stores were made key a store only away from their defaults (older stores resume).
    default = ev.resume_key(_cfg(ckpts, "unused"))
    assert not {"clock_stages", "encoder_stride"} & set(default)
    assert ev.resume_key(cfg)["clock_stages"] == "state"
    assert ev.resume_key(_cfg(ckpts, "unused", encoder_stride=3))["encoder_stride"] == 3


def test_clipped_fraction_counts_coordinates_outside_the_action_range_within_the_episode():
    actions = np.array([[0.5, 1.5], [-2.0, 1.0], [0.0, -1.0001], [9.0, 9.0]], np.float32)  # the last step: past T
    # 3 executed steps x 2 coordinates; outside [-1, 1]: 1.5, -2.0, -1.0001 (1.0 exactly is in range).
    assert float(wiring.clipped_fraction(jnp.asarray(actions), 3)) == pytest.approx(3 / 6)
    assert float(wiring.clipped_fraction(jnp.zeros((5, 2)), 5)) == 0.0
