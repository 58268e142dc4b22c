"""PointLoc, the framework's second network: sampling and grouping against brute force, the pure
API under jit, the summary's counts, gradients, and one short train.py run and its eval report
through the same code as localize."""

import functools
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax.traverse_util import flatten_dict

from slicetr_jax import model, tasks
from slicetr_jax.evaluation import inference, runner
from slicetr_jax.model import pointloc, summary
from slicetr_jax.training import checkpoint, mesh as mesh_lib, optim, recipe, state as state_lib
from train_runs import FAST, metrics, train

TINY = pointloc.get_preset("tiny")
# Compiled once: op by op, every shape of the loops and gathers would compile on its own.
sample = jax.jit(pointloc.sample_points, static_argnums=2)


# --- sampling and grouping -------------------------------------------------------------------


def test_sample_points_draws_valid_rows_stratified_and_per_frame():
  points = np.arange(2 * 10 * 4, dtype=np.float32).reshape(2, 10, 4)
  valid = np.zeros((2, 10), bool)
  valid[0, [1, 2, 4, 7, 8, 9]] = True  # 6 valid rows with holes
  valid[1, [3, 5]] = True  # fewer than asked for: members repeat in order
  out = np.asarray(sample(points, valid, 4))
  assert out.shape == (2, 4, 3) and out.dtype == np.float32
  # floor((i + 0.5) * n / 4): members 0, 2, 3, 5 of rows [1, 2, 4, 7, 8, 9]; 0, 0, 1, 1 of [3, 5]
  np.testing.assert_array_equal(out[0], points[0, [1, 4, 7, 9], :3])
  np.testing.assert_array_equal(out[1], points[1, [3, 3, 5, 5], :3])
  # A frame's draw does not depend on the rest of the batch; an empty frame gives zeros.
  alone = sample(points[:1], valid[:1], 4)
  np.testing.assert_array_equal(alone[0], out[0])
  empty = sample(points[:1], np.zeros((1, 10), bool), 4)
  np.testing.assert_array_equal(empty, 0.0)
  # Training draws: random members, still valid rows only, one per stratum.
  drawn = np.asarray(sample(points, valid, 4, jax.random.key(3)))
  rows = drawn[0, :, 0] / 4
  assert set(rows.astype(int)) <= {1, 2, 4, 7, 8, 9} and np.all(np.diff(rows) > 0)
  with pytest.raises(ValueError, match="sample_points expects valid of shape"):
    pointloc.sample_points(points, valid[:, :5], 4)


def _fps_reference(xyz, m):
  picked, distance = [0], np.full(len(xyz), np.inf)
  for _ in range(m - 1):
    distance = np.minimum(distance, np.sum((xyz - xyz[picked[-1]]) ** 2, -1))
    picked.append(int(np.argmax(distance)))
  return picked


def _ball_reference(xyz, center, radius, k):
  inside = np.flatnonzero(np.sum((xyz - center) ** 2, -1) <= radius**2)[:k]
  return np.concatenate([inside, np.full(k - len(inside), inside[0])])


def test_farthest_point_sampling_and_ball_query_match_brute_force():
  xyz = np.asarray(jax.random.uniform(jax.random.key(0), (2, 60, 3)) * 4.0)
  fps = jax.jit(pointloc.farthest_point_sample, static_argnums=1)
  ball_query = jax.jit(pointloc.ball_query, static_argnums=(2, 3))
  idx = np.asarray(fps(xyz, 12))
  assert idx.shape == (2, 12) and idx.dtype == np.int32
  for b in range(2):
    assert idx[b].tolist() == _fps_reference(xyz[b], 12)
  centers = np.take_along_axis(xyz, idx[..., None], 1)
  balls = np.asarray(ball_query(xyz, centers, 1.0, 8))
  assert balls.shape == (2, 12, 8)
  for b in range(2):
    for j in range(12):
      np.testing.assert_array_equal(balls[b, j], _ball_reference(xyz[b], centers[b, j], 1.0, 8))
  # Far from the sensor the distances keep the precision a small radius needs.
  far = xyz + np.float32([70.0, -70.0, 0.0])
  np.testing.assert_array_equal(ball_query(far, centers + np.float32([70, -70, 0]), 1.0, 8), balls)
  # Duplicates (a frame with fewer points than N) are harmless: FPS repeats the first point.
  twice = np.asarray(fps(np.repeat(xyz[:, :3], 2, axis=1), 5))
  assert set(twice[0, :3] % 3) == {0, 1, 2} and twice[0, 3] == twice[0, 4] == 0


# --- the network through slicetr_jax.model's API ---------------------------------------------


@functools.partial(jax.jit, static_argnames=("model_config", "train"))
def run(variables, points, model_config, train=False):
  return model.apply(variables, points, model_config=model_config, train=train)


@pytest.fixture(scope="module")
def tiny():
  points = jax.random.normal(jax.random.key(1), (4, TINY.num_points, 3)) * 10.0
  # model.init's shared draws, which the train.py run below reuses (a jitted init would compile
  # one large program of its own).
  return model.init(TINY, jax.random.key(0)), points


def test_the_api_dispatches_on_the_config_and_outputs_have_static_shapes(tiny):
  variables, points = tiny
  assert isinstance(model.network_of(TINY).apply, type(pointloc.apply))
  assert set(variables) == {"params", "batch_stats"}
  assert set(variables["params"]) == {"backbone", "pose_regressor", "pose_loss_weights"}
  out = run(variables, points, TINY)
  assert out["pose"].shape == (4, 6) and out["pose"].dtype == jnp.float32
  assert out["s_t"].shape == () and float(out["s_r"]) == -3.0
  # One frame without the batch axis is the same frame in a batch (eval-mode BatchNorm).
  one = run(variables, points[0], TINY)
  np.testing.assert_allclose(one["pose"], out["pose"][0], rtol=1e-4, atol=1e-4)
  with pytest.raises(ValueError, match=r"points must have shape \(B, 512, 3\)"):
    model.apply(variables, points[:, :100], model_config=TINY)
  with pytest.raises(TypeError, match="no network for a dict"):
    model.init_boxed({}, jax.random.key(0))


@pytest.mark.parametrize("name", sorted(pointloc.PRESETS))
def test_summary_parameters_add_up(name):
  config = pointloc.PRESETS[name]
  rows = summary.blocks(config)
  assert rows[-1].params == model.param_count(config)
  assert [r.name.split(" (")[0] for r in rows[:4]] == ["SetAbstraction"] * 4
  assert rows[-1].params == {"paper": 2_189_769, "tiny": 551_145}[name]


def test_analytic_flops_are_the_matrix_products_of_xla_cost_analysis():
  # One frame without the batch axis: the program the API test above compiled, so a cache hit.
  frame = jax.ShapeDtypeStruct(model.sample_input(TINY).shape[1:], jnp.float32)
  cost = run.lower(model.abstract_variables(TINY), frame, TINY).compile().cost_analysis()
  cost = cost[0] if isinstance(cost, list) else cost
  # XLA also counts normalization, activations, distances and index arithmetic.
  assert 0.6 < summary.total_flops(TINY) / cost["flops"] <= 1.0


@pytest.mark.parametrize(
  "changes, field",
  [
    (dict(centers=(600, 64, 32, 16)), "centers"),
    (dict(centers=(128, 256, 32, 16)), "centers"),
    (dict(radii=(1.0, 2.0)), "radii"),
    (dict(neighbors=(16, 16, 16, 40)), "neighbors"),
    (dict(sa_widths=((32,), (), (8,), (8,))), "sa_widths"),
    (dict(sampling="random"), "sampling"),
    (dict(dtype="int8"), "dtype"),
  ],
)
def test_invalid_configs_name_the_field(changes, field):
  with pytest.raises(ValueError, match=f"PointLocConfig.{field}"):
    TINY.replace(**changes)


# --- a train.py run and its eval, through localize's code ------------------------------------


@pytest.fixture(scope="module")
def trained(tfds_dir, tmp_path_factory):
  """A 10-step train.py run of the tiny PointLoc: (workdir, its summary)."""
  workdir = tmp_path_factory.mktemp("pointloc")
  return workdir, train("pointloc:tiny", tfds_dir, workdir, FAST, num_steps=10)  # FAST: no pairs


def test_pointloc_trains_and_evaluates_with_the_localize_reports(trained):
  task = tasks.get("pointloc")
  assert task.predicts_poses and isinstance(task, tasks.Localize)
  workdir, summary_ = trained
  last = metrics(workdir)[-1]
  assert last["step"] == 10 and np.isfinite(last["loss"]) and np.isfinite(last["grad_norm"])
  assert last["eval_translation_error_m"] > 0 and 0 <= last["eval_rotation_error_deg"] <= 180
  assert summary_["steps"] == 10
  meta = checkpoint.read_meta(checkpoint.manager(workdir))
  assert (meta["task"], meta["model"]) == ("pointloc", "tiny")
  assert len(meta["translation_mean"]) == 3
  scores = runner.evaluate(None, workdir, show_progress=False)  # eval.py --workdir alone
  out = workdir / "eval" / "test"
  saved = json.loads((out / "metrics.json").read_text())
  assert (saved["split"], saved["step"], saved["examples"]) == ("test", 10, 60)
  assert saved["metrics"]["overall"] == scores["test"]["overall"]
  assert saved["metrics"]["overall"]["num_frames"] == 60
  assert "Table II" in (out / "report.md").read_text()
  assert (out / "trajectory.png").read_bytes()[:4] == b"\x89PNG"


def test_the_pose_loss_s_gradients_reach_every_parameter(trained):
  """The run's steps moved every parameter from its initial value, the first layer's through
  the sampling and the balls: Adam leaves a parameter whose gradients are all zero where it
  was (a separate gradient program would compile for 15 s). Train mode moved the BatchNorm
  statistics, and nothing became non-finite."""
  workdir, _ = trained
  config = recipe.from_json(checkpoint.read_meta(checkpoint.manager(workdir))["config"])
  # The run's initial state, as train.py creates it from the seed.
  tx = optim.make_optimizer(config.optimizer, steps_per_epoch=1)
  _, shardings = state_lib.state_shardings(TINY, tx, mesh_lib.make_mesh())
  start = state_lib.create(TINY, tx, shardings, jax.random.key(config.seed))
  init = flatten_dict({"params": start.params, "batch_stats": start.batch_stats})
  got = flatten_dict(inference.load(workdir)[0])
  assert got.keys() == init.keys()
  assert all(np.isfinite(np.asarray(x)).all() for x in got.values())
  still = [k for k in init if np.array_equal(got[k], init[k])]
  assert not still, still
  # Adam moves a parameter by about the learning rate a step, 10 steps here.
  moved = max(float(np.abs(got[k] - init[k]).max()) for k in init if k[0] == "params")
  assert moved < 10 * 4 * config.optimizer.learning_rate, moved


def test_points_used_is_the_task_s_own_count():
  """eval.py --scans counts the rows the network reads: the slicer's radii for the Slice
  Transformer, every valid row for PointLoc (no range cut-off)."""
  from slicetr_jax.slicing import SliceConfig

  points = np.zeros((4, 4), np.float32)
  points[:, 0] = [1.0, 50.0, 80.0, 200.0]  # two beyond max_radius = 70 m
  valid = np.array([True, True, True, False])
  config = SliceConfig(max_radius=70.0)
  assert tasks.get("localize").points_used(points, valid, config) == 2
  assert tasks.get("pointloc").points_used(points, valid, config) == 3
