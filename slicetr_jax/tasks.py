"""The jobs a run can do, one object each: what it feeds the network, how it trains, evaluates,
predicts and is scored. ``train.py``, ``eval.py``, ``slicetr_jax.evaluation`` and ``bench/`` ask
the task for all of these; none of them looks at the task's name.

    task = tasks.get(config.task)             # Pretext(), Localize(), PointLoc() or Classify()
    model_config = task.model_config(config, meta)
    step = functools.partial(task.train_step, model_config=..., slice_config=..., tx=tx,
                             **task.step_args(meta), **task.train_args(config))

Adding a job is adding one subclass of :class:`Task` to :data:`TASKS` (and a recipe in
``configs/``); a job on another network sets its ``model_config`` and what the network reads
(:class:`PointLoc`: :class:`Localize` on PointLoc, the raw points instead of slices). Every
step takes a state and a batch ``{'points': (B, Nmax, 4), 'valid': (B, Nmax), ...}`` sharded
over ``data`` (plus the task's :attr:`Task.batch_keys`) and returns metrics averaged over the
global batch. Train steps draw all their randomness from ``state.rng``; eval
steps are deterministic given their ``key``.
"""

from __future__ import annotations

import abc
import pathlib
from typing import Any, Callable, ClassVar, Mapping, Sequence

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax
import tqdm

from slicetr_jax import geometry, losses, pretext
from slicetr_jax import model as model_lib
from slicetr_jax.evaluation import metrics, report
from slicetr_jax.slicing import SliceConfig, keep_mask, normalize_objects, slice_frames
from slicetr_jax.training import mesh as mesh_lib
from slicetr_jax.training.state import TrainState

Metrics = dict[str, jax.Array]
Meta = Mapping[str, Any]


# --- shared pieces of the steps --------------------------------------------------------------


def apply_gradients(
  state: TrainState, tx: optax.GradientTransformation, grads, batch_stats, key: jax.Array
) -> TrainState:
  """One optimizer update; ``key`` becomes the state's next RNG."""
  with jax.named_scope("optimizer"):  # the scopes name the phases in profiles
    updates, opt_state = tx.update(grads, state.opt_state, state.params)
    params = optax.apply_updates(state.params, updates)
  return state.replace(
    step=state.step + 1,
    params=params,
    batch_stats=batch_stats,
    opt_state=opt_state,
    rng=jax.random.key_data(key),
  )


def _train_apply(state: TrainState, params, inputs: jax.Array, model_config, key: jax.Array):
  return model_lib.apply(
    {"params": params, "batch_stats": state.batch_stats},
    mesh_lib.constrain_batch(inputs),
    model_config=model_config,
    train=True,
    rngs={"dropout": key},
  )


def _cross_entropy_update(
  state: TrainState,
  tx: optax.GradientTransformation,
  slices: jax.Array,
  labels: jax.Array,
  model_config,
  k_drop: jax.Array,
  key: jax.Array,
) -> tuple[TrainState, Metrics]:
  """One optimizer step on the cross-entropy of (B, S, D, 3) slices against (B,) labels."""

  def loss_fn(params):
    outputs, batch_stats = _train_apply(state, params, slices, model_config, k_drop)
    return losses.softmax_cross_entropy(outputs["logits"], labels), (batch_stats, outputs)

  (loss, (batch_stats, outputs)), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params)
  metrics_ = {
    "loss": loss,
    "accuracy": losses.accuracy(outputs["logits"], labels),
    "grad_norm": optax.tree.norm(grads),
  }
  return apply_gradients(state, tx, grads, batch_stats, key), metrics_


def _option(config: ml_collections.ConfigDict, block: str, field: str, default: Any) -> Any:
  """``config[block][field]``, or ``default`` where a saved config predates it."""
  return config.get(block, {}).get(field, default)


def _fused_bn(config: ml_collections.ConfigDict) -> bool:
  """``config.fused_bn``; True where a saved config predates the field (what it ran)."""
  return bool(config.get("fused_bn", True))


def _num_pairs(config: ml_collections.ConfigDict) -> int:
  """``config.num_pairs``; the paper's depth where a saved config predates the field."""
  return int(config.get("num_pairs", model_lib.ModelConfig.num_pairs))


def _mean_eval(sums: Mapping[str, np.ndarray], batches: int) -> dict[str, float]:
  return {f"eval_{k}": float(v) / batches for k, v in sums.items() if np.ndim(v) == 0}


# --- the interface ---------------------------------------------------------------------------


class Task(abc.ABC):
  """One job. Subclasses set the class attributes and the three steps.

  Attributes:
    name: the recipe's ``config.task``.
    batch_keys: the features a batch carries to the device.
    features: dataset features the job needs besides ``points`` (checked before training).
    shown: metric -> short name, for the progress bar.
    summary_keys: metrics the end-of-run summary shows first.
    carried: per-example features kept beside the predictions in reports, when present.
    predicts_poses: the job's predictions are (B, 6) poses (``eval.py --scans``).
  """

  name: ClassVar[str]
  batch_keys: ClassVar[tuple[str, ...]] = ("points", "valid")
  features: ClassVar[tuple[str, ...]] = ()
  shown: ClassVar[Mapping[str, str]]
  summary_keys: ClassVar[tuple[str, ...]]
  carried: ClassVar[tuple[str, ...]]
  predicts_poses: ClassVar[bool] = False

  def __repr__(self) -> str:
    return f"{type(self).__name__}()"

  # --- set-up ----------------------------------------------------------------------------------

  def dataset_meta(self, info: Any) -> dict[str, Any]:
    """What the checkpoint keeps of the dataset's ``info`` (e.g. the class count)."""
    del info
    return {}

  def fit_meta(self, train_source: Sequence[Mapping[str, Any]], show: bool) -> dict[str, Any]:
    """What the job computes once from its training split and checkpoints (JSON values)."""
    del train_source, show
    return {}

  def complete_meta(
    self, meta: Meta, saved_shapes: Callable[[], Mapping[str, Any]]
  ) -> dict[str, Any]:
    """``meta`` of an older checkpoint, completed from its arrays' shapes where it lacks a key."""
    del saved_shapes
    return dict(meta)

  @abc.abstractmethod
  def model_overrides(self, config: ml_collections.ConfigDict, meta: Meta) -> dict[str, Any]:
    """The ``ModelConfig`` fields the job sets: its head, and what the head needs."""

  def model_config(
    self, config: ml_collections.ConfigDict, meta: Meta | None = None
  ) -> model_lib.NetworkConfig:
    """The network of a recipe: its Slice Transformer preset, the job's head, and the config's
    options. A ValueError when the recipe's slicing does not produce the preset's D."""
    # .get: configs saved before these options existed ran their defaults.
    model_config = model_lib.get_preset(
      config.model,
      dtype=config.dtype,
      attention=config.attention,
      remat=config.remat,
      fused_bn=_fused_bn(config),
      num_pairs=_num_pairs(config),
      input_channels=_option(config, "input", "channels", "xyz"),
      input_scale=float(_option(config, "input", "scale", 1.0)),
      **self.model_overrides(config, meta or {}),
    )
    if model_config.points_per_slice != config.slicing.points_per_slice:
      raise ValueError(
        f"slicing.points_per_slice={config.slicing.points_per_slice} must equal "
        f"the {config.model!r} preset's D={model_config.points_per_slice}"
      )
    return model_config

  def step_args(self, meta: Meta) -> dict[str, Any]:
    """Keyword arguments of every step of this job, from the checkpoint's meta."""
    del meta
    return {}

  def train_args(self, config: ml_collections.ConfigDict) -> dict[str, Any]:
    """Keyword arguments of the train step only, from the recipe."""
    del config
    return {}

  # --- steps -----------------------------------------------------------------------------------

  @abc.abstractmethod
  def train_step(
    self,
    state: TrainState,
    batch: Mapping[str, jax.Array],
    *,
    model_config: model_lib.NetworkConfig,
    slice_config: SliceConfig,
    tx: optax.GradientTransformation,
    **args,
  ) -> tuple[TrainState, Metrics]:
    """One optimizer step on a training batch; metrics averaged over the global batch."""

  @abc.abstractmethod
  def eval_step(
    self,
    state: TrainState,
    batch: Mapping[str, jax.Array],
    key: jax.Array,
    *,
    model_config: model_lib.NetworkConfig,
    slice_config: SliceConfig,
    **args,
  ) -> Metrics:
    """Metrics of an eval batch (eval-mode slicing and BatchNorm), deterministic in ``key``."""

  @abc.abstractmethod
  def predict(
    self,
    variables: Mapping[str, Any],
    batch: Mapping[str, jax.Array],
    *,
    model_config: model_lib.NetworkConfig,
    slice_config: SliceConfig,
    **args,
  ) -> jax.Array:
    """The job's predictions for a padded batch (B leading, or as :meth:`per_example` reads)."""

  def reduce_eval(self, sums: Mapping[str, np.ndarray], batches: int) -> dict[str, float]:
    """The eval metrics of a run from the per-batch metrics summed over ``batches``."""
    return _mean_eval(sums, batches)

  def per_example(self, out: np.ndarray, real: int) -> np.ndarray:
    """The first ``real`` examples' rows of a :meth:`predict` output (B, ...)."""
    return out[:real]

  def points_used(self, points: np.ndarray, valid: np.ndarray, slice_config: SliceConfig) -> int:
    """How many of a frame's (Nmax, C) rows (``valid``: (Nmax,) bool) the network reads: the
    slicer keeps those within ``[min_radius, max_radius]`` (``slicing.keep_mask``)."""
    return int(np.count_nonzero(keep_mask(points, valid, slice_config)))

  # --- reports ---------------------------------------------------------------------------------

  def report_context(self, builder: Any) -> dict[str, Any]:
    """What the reports need of the dataset besides the predictions (names, map)."""
    del builder
    return {}

  @abc.abstractmethod
  def score(self, result: Mapping[str, np.ndarray], **context) -> dict[str, Any]:
    """The report's figures from ``runner.predict_split``'s result and the report context."""

  def headline(self, scores: Mapping[str, Any]) -> str:
    """One line of the main figures."""
    return f"accuracy {scores['accuracy']:.1%}, mean per-class {scores['class_accuracy']:.1%}" + (
      f" (chance {scores['chance']:.1%})" if "chance" in scores else ""
    )

  @abc.abstractmethod
  def write_files(
    self,
    out: pathlib.Path,
    result: Mapping[str, np.ndarray],
    scores: Mapping[str, Any],
    header: Mapping[str, Any],
    **context,
  ) -> list[str]:
    """Writes the job's predictions CSV and plots into ``out``; returns its report.md body."""


# --- pretext ---------------------------------------------------------------------------------


def permutation_names() -> list[str]:
  """The 24 labels as the permutations they name, e.g. '0123' (the identity), '1032'."""
  return ["".join(map(str, p)) for p in pretext.PERMUTATIONS]


class Pretext(Task):
  """Quadrant shuffling: which of the 24 permutations reordered the frame (paper Sec. III-A)."""

  name = "pretext"
  shown = {"loss": "loss", "accuracy": "acc", "frames_per_s": "fps"}
  summary_keys = ("loss", "accuracy")
  carried = ("sequence_id", "frame_id")

  def model_overrides(self, config, meta):
    return {"head": "classification", "num_classes": pretext.NUM_PERMUTATIONS}

  def train_args(self, config):
    return {"yaw_jitter": float(np.deg2rad(config.yaw_jitter_deg))}

  def train_step(self, state, batch, *, model_config, slice_config, tx, yaw_jitter: float = 0.0):
    """Slice (training mode), shuffle quadrants with per-example labels, one optimizer step."""
    key = jax.random.wrap_key_data(state.rng)
    key, k_yaw, k_slice, k_label, k_drop = jax.random.split(key, 5)
    with jax.named_scope("slicing"):
      points = batch["points"]
      if yaw_jitter > 0:
        points, _ = pretext.random_yaw(k_yaw, points, max_angle=yaw_jitter)
      slices, _ = slice_frames(points, batch["valid"], slice_config, key=k_slice)
      shuffled, labels = pretext.make_pretext_batch(k_label, slices)
    return _cross_entropy_update(state, tx, shuffled, labels, model_config, k_drop, key)

  def eval_step(self, state, batch, key, *, model_config, slice_config):
    """Evaluation-mode slicing and BatchNorm; labels from ``key``, so a fixed key fixes them."""
    slices, _ = slice_frames(batch["points"], batch["valid"], slice_config)
    shuffled, labels = pretext.make_pretext_batch(key, slices)
    outputs = model_lib.apply(state.variables, shuffled, model_config=model_config)
    return {
      "loss": losses.softmax_cross_entropy(outputs["logits"], labels),
      "accuracy": losses.accuracy(outputs["logits"], labels),
    }

  def predict(self, variables, batch, *, model_config, slice_config):
    """(24, B) predicted labels: row ``l`` is every frame shuffled by permutation ``l``."""
    slices, _ = slice_frames(batch["points"], batch["valid"], slice_config)

    def predict(label):
      shuffled = pretext.shuffle_quadrants(slices, jnp.full(slices.shape[:1], label))
      return jnp.argmax(
        model_lib.apply(variables, shuffled, model_config=model_config)["logits"], -1
      ).astype(jnp.int32)

    # One permutation at a time: 24 copies of a paper-size batch would not fit.
    return jax.lax.map(predict, jnp.arange(pretext.NUM_PERMUTATIONS))

  def per_example(self, out, real):
    return out[:, :real].T  # (24, B) -> (B, 24)

  def score(self, result, **context):
    """Accuracy over all 24 permutations of every frame, and the 24 x 24 confusion matrix."""
    pred = result["prediction"]
    true = np.broadcast_to(np.arange(pretext.NUM_PERMUTATIONS), pred.shape)
    out = metrics.classification_metrics(true.ravel(), pred.ravel(), permutation_names())
    out["chance"] = 1 / pretext.NUM_PERMUTATIONS
    out["num_frames"] = len(pred)
    return out

  def write_files(self, out, result, scores, header, **context):
    report.permutations_csv(out / report.PREDICTIONS, result, permutation_names())
    return report.classification_files(
      out, scores, header, permutation_names(), self.name, per="permutation"
    )


# --- localization ----------------------------------------------------------------------------


def pose_target(pose: jax.Array, stats: losses.TranslationStats) -> jax.Array:
  """(B, 6) poses in meters/radians -> the regression target: translation normalized."""
  return jnp.concatenate([stats.normalize(pose[:, :3]), pose[:, 3:]], axis=-1)


def pose_error_means(pred: jax.Array, pose: jax.Array, stats: losses.TranslationStats) -> Metrics:
  """Mean errors of predicted (B, 6) poses (normalized translation) against the truth.

  Returns ``translation_error_m`` (mean Euclidean distance, meters), ``rotation_error_deg``
  (mean over roll, pitch and yaw of the wrapped absolute angle difference, degrees) and the
  per-axis ``mae_{x,y,z}_m`` and ``mae_{roll,pitch,yaw}_deg``: the batch means of
  :func:`slicetr_jax.evaluation.metrics.pose_errors`.
  """
  pred = jnp.concatenate([stats.denormalize(pred[:, :3]), pred[:, 3:]], axis=-1)
  e = metrics.pose_errors(pred, pose, geodesic=False)
  dr = jnp.abs(jnp.rad2deg(e.rotation))
  out = {"translation_error_m": jnp.mean(e.translation_norm), "rotation_error_deg": jnp.mean(dr)}
  for i, axis in enumerate(metrics.TRANSLATION_AXES):
    out[f"mae_{axis}_m"] = jnp.mean(jnp.abs(e.translation[:, i]))
  for i, angle in enumerate(metrics.ROTATION_AXES):
    out[f"mae_{angle}_deg"] = jnp.mean(dr[:, i])
  return out


def translation_stats(
  source: Sequence[Mapping[str, Any]], show: bool = False
) -> losses.TranslationStats:
  """Per-axis translation statistics of a training split."""
  poses = np.stack(
    [
      source[i]["pose"]
      for i in tqdm.trange(
        len(source), desc="translation statistics", unit="frame", disable=not show, leave=False
      )
    ]
  )
  return losses.TranslationStats.from_poses(poses)


class Localize(Task):
  """6DoF pose regression against the map the training drives cover (paper Sec. III-C)."""

  name = "localize"
  batch_keys = ("points", "valid", "pose")
  features = ("pose",)
  shown = {
    "loss": "loss",
    "translation_error_m": "t_err_m",
    "rotation_error_deg": "r_err_deg",
    "frames_per_s": "fps",
  }
  summary_keys = (
    "loss",
    "translation_error_m",
    "rotation_error_deg",
    "mae_x_m",
    "mae_y_m",
    "mae_z_m",
    "mae_roll_deg",
    "mae_pitch_deg",
    "mae_yaw_deg",
  )
  carried = ("pose", "sequence_id", "frame_id")
  predicts_poses = True

  def fit_meta(self, train_source, show):
    stats = translation_stats(train_source, show)
    return {"translation_mean": stats.mean.tolist(), "translation_std": stats.std.tolist()}

  def model_overrides(self, config, meta):
    return {
      "head": "pose",
      "init_s_t": config.pose_loss.init_s_t,
      "init_s_r": config.pose_loss.init_s_r,
      "rotation_loss": _option(config, "pose_loss", "rotation", "per_angle"),
      "rotation_norm": _option(config, "pose_head", "rotation_norm", "layernorm"),
    }

  def network_input(
    self,
    batch: Mapping[str, jax.Array],
    *,
    model_config: model_lib.NetworkConfig,
    slice_config: SliceConfig,
    key: jax.Array | None = None,
  ) -> jax.Array:
    """What the network reads of a batch: (B, S, D, 3) slices, training-mode slicing when
    ``key`` is given."""
    del model_config
    return slice_frames(batch["points"], batch["valid"], slice_config, key=key)[0]

  def step_args(self, meta):
    if "translation_mean" not in meta:
      raise ValueError("the checkpoint's meta has no translation statistics")
    return {
      "stats": losses.TranslationStats(
        np.float32(meta["translation_mean"]), np.float32(meta["translation_std"])
      )
    }

  def train_step(self, state, batch, *, model_config, slice_config, tx, stats):
    """The network's input (training mode: slicing, or PointLoc's point draw), the pose
    regressed with the learnable-weight pose loss."""
    key = jax.random.wrap_key_data(state.rng)
    key, k_input, k_drop = jax.random.split(key, 3)
    with jax.named_scope("slicing"):
      inputs = self.network_input(
        batch, model_config=model_config, slice_config=slice_config, key=k_input
      )
    target = pose_target(batch["pose"], stats)

    def loss_fn(params):
      outputs, batch_stats = _train_apply(state, params, inputs, model_config, k_drop)
      loss, aux = losses.pose_loss(
        outputs["pose"], target, outputs["s_t"], outputs["s_r"], model_config.rotation_loss
      )
      return loss, (batch_stats, outputs, aux)

    (loss, (batch_stats, outputs, aux)), grads = jax.value_and_grad(loss_fn, has_aux=True)(
      state.params
    )
    errors = pose_error_means(outputs["pose"], batch["pose"], stats)
    metrics_ = {
      "loss": loss,
      **aux,
      "grad_norm": optax.tree.norm(grads),
      "translation_error_m": errors["translation_error_m"],
      "rotation_error_deg": errors["rotation_error_deg"],
    }
    return apply_gradients(state, tx, grads, batch_stats, key), metrics_

  def eval_step(self, state, batch, key, *, model_config, slice_config, stats):
    """Evaluation-mode input; the pose loss and the errors in meters and degrees."""
    del key  # deterministic
    inputs = self.network_input(batch, model_config=model_config, slice_config=slice_config)
    outputs = model_lib.apply(state.variables, inputs, model_config=model_config)
    loss, aux = losses.pose_loss(
      outputs["pose"],
      pose_target(batch["pose"], stats),
      outputs["s_t"],
      outputs["s_r"],
      model_config.rotation_loss,
    )
    return {
      "loss": loss,
      "translation_l1": aux["translation_l1"],
      "rotation_cos": aux["rotation_cos"],
      **pose_error_means(outputs["pose"], batch["pose"], stats),
    }

  def predict(self, variables, batch, *, model_config, slice_config, stats):
    """(B, 6) predicted poses [x, y, z, roll, pitch, yaw], meters and radians in [-pi, pi)."""
    inputs = self.network_input(batch, model_config=model_config, slice_config=slice_config)
    pose = model_lib.apply(variables, inputs, model_config=model_config)["pose"]
    return jnp.concatenate([stats.denormalize(pose[:, :3]), geometry.wrap_angle(pose[:, 3:])], -1)

  def report_context(self, builder):
    map_path = pathlib.Path(builder.data_dir) / "map.npy"  # built-in worlds write one
    return {"map_xy": np.load(map_path)[:, :2] if map_path.exists() else None}

  def score(self, result, *, groups=None, **context):
    """:func:`metrics.localization_metrics`, plus ``per_sequence`` (Table III layout) when the
    split has several groups: sequences, or what ``groups`` maps the (N,) sequence ids to
    (Apollo-SouthBay: routes; ``datasets.report_groups``)."""
    pred = result["prediction"]
    out = {"overall": metrics.localization_metrics(pred, result["pose"])}
    if "sequence_id" in result:
      names = (groups or (lambda ids: ids))(result["sequence_id"])
      if len(np.unique(names)) > 1:
        out["per_sequence"] = metrics.grouped_localization_metrics(pred, result["pose"], names)
    return out

  def headline(self, scores):
    m = scores["overall"]
    return (
      f"translation {m['translation_error_m']:.3g} m (Table II Trans {m['trans_mae_m']:.3g}"
      f" m), rotation {m['rotation_angle_deg']:.3g}°, within 5 m/5° "
      f"{m['within_5m_5deg']:.0%}"
    )

  def write_files(self, out, result, scores, header, *, map_xy=None, **context):
    report.poses_csv(out / report.PREDICTIONS, result)
    return report.localization_files(out, result, scores, header, map_xy)


class PointLoc(Localize):
  """Localization with PointLoc (Wang et al., 2021), the paper's Table II baseline: the same
  targets, loss, steps, metrics and reports as :class:`Localize`, on another network that
  reads the raw points (``model.pointloc``, ``configs/pointloc.py``)."""

  name = "pointloc"

  def model_overrides(self, config, meta):
    return {
      "init_s_t": config.pose_loss.init_s_t,
      "init_s_r": config.pose_loss.init_s_r,
      "rotation_loss": _option(config, "pose_loss", "rotation", "per_angle"),
    }

  def model_config(self, config, meta=None):
    """The recipe's PointLoc preset (``model.pointloc.PRESETS``) and its options."""
    for field in ("attention", "remat"):  # Slice Transformer options PointLoc has no use for
      if config.get(field) is not None:
        raise ValueError(
          f"{field}={config[field]!r}: PointLoc has no {field} option; leave it unset"
        )
    if _num_pairs(config) != model_lib.ModelConfig.num_pairs:
      raise ValueError(
        f"num_pairs={config.num_pairs!r}: PointLoc has no local feature block; "
        f"leave it at {model_lib.ModelConfig.num_pairs}"
      )
    if (_option(config, "input", "channels", "xyz"), _option(config, "input", "scale", 1.0)) != (
      "xyz",
      1.0,
    ):
      raise ValueError(
        "input.channels / input.scale: PointLoc reads the raw points in meters; leave them unset"
      )
    return model_lib.pointloc.get_preset(
      config.model,
      dtype=config.dtype,
      fused_bn=_fused_bn(config),
      **self.model_overrides(config, meta or {}),
    )

  def network_input(self, batch, *, model_config, slice_config, key=None):
    """(B, N, 3): N of each frame's valid points, a stratified draw (random with ``key``)."""
    del slice_config  # no slicing
    return model_lib.pointloc.sample_points(
      batch["points"], batch["valid"], model_config.num_points, key
    )

  def points_used(self, points, valid, slice_config):
    """Every valid row: PointLoc has no range cut-off."""
    del points, slice_config
    return int(np.count_nonzero(valid))


# --- classification --------------------------------------------------------------------------


def object_slices(
  batch: Mapping[str, jax.Array], slice_config: SliceConfig, key: jax.Array | None = None
) -> jax.Array:
  """Centred, unit-normalized objects sliced about their up axis: (B, S, D, 3)."""
  points = normalize_objects(batch["points"], batch["valid"])
  return slice_frames(points, batch["valid"], slice_config, key=key)[0]


class Classify(Task):
  """Object classification, fine-tuned from the pretext backbone (paper Sec. V-B)."""

  name = "classify"
  batch_keys = ("points", "valid", "label")
  features = ("label",)
  shown = {"loss": "loss", "accuracy": "acc", "frames_per_s": "fps"}
  summary_keys = ("loss", "accuracy", "class_accuracy")
  carried = ("label", "object_id")

  def dataset_meta(self, info):
    return {"num_classes": int(info.features["label"].num_classes)}

  def complete_meta(self, meta, saved_shapes):
    meta = dict(meta)
    if "num_classes" not in meta:  # checkpoints written before meta kept it
      try:
        meta["num_classes"] = int(saved_shapes()["params"]["classification_head"]["fc2"]["bias"][0])
      except (KeyError, IndexError):
        raise ValueError("the checkpoint has no classification head") from None
    return meta

  def model_overrides(self, config, meta):
    if "num_classes" not in meta:
      raise ValueError("classify: the class count is unknown (no num_classes in the meta)")
    return {"head": "classification", "num_classes": int(meta["num_classes"])}

  def train_step(self, state, batch, *, model_config, slice_config, tx):
    """Normalize and slice the objects (training mode), cross-entropy on the labels."""
    key = jax.random.wrap_key_data(state.rng)
    key, k_slice, k_drop = jax.random.split(key, 3)
    with jax.named_scope("slicing"):
      slices = object_slices(batch, slice_config, k_slice)
    labels = batch["label"].astype(jnp.int32)
    return _cross_entropy_update(state, tx, slices, labels, model_config, k_drop, key)

  def eval_step(self, state, batch, key, *, model_config, slice_config):
    """Loss, accuracy, and per-class hit/total counts (B-summed, (C,)) for mean class accuracy."""
    del key  # deterministic
    slices = object_slices(batch, slice_config)
    labels = batch["label"].astype(jnp.int32)
    logits = model_lib.apply(state.variables, slices, model_config=model_config)["logits"]
    one_hot = jax.nn.one_hot(labels, model_config.num_classes)
    hit = (jnp.argmax(logits, -1) == labels)[:, None] * one_hot
    return {
      "loss": losses.softmax_cross_entropy(logits, labels),
      "accuracy": losses.accuracy(logits, labels),
      "class_hits": jnp.sum(hit, 0),
      "class_counts": jnp.sum(one_hot, 0),
    }

  def reduce_eval(self, sums, batches):
    out = _mean_eval(sums, batches)
    seen = sums["class_counts"] > 0  # mean per-class accuracy over the classes present
    out["eval_class_accuracy"] = float(
      np.mean(sums["class_hits"][seen] / sums["class_counts"][seen])
    )
    return out

  def predict(self, variables, batch, *, model_config, slice_config):
    """(B, C) logits of the normalized, sliced objects."""
    logits = model_lib.apply(
      variables, object_slices(batch, slice_config), model_config=model_config
    )["logits"]
    return logits.astype(jnp.float32)

  def report_context(self, builder):
    return {"class_names": list(builder.info.features["label"].names)}

  def score(self, result, *, class_names=None, **context):
    """Overall and mean per-class accuracy, the per-class table and the confusion matrix."""
    pred = result["prediction"]
    names = list(class_names) if class_names is not None else [str(i) for i in range(pred.shape[1])]
    return metrics.classification_metrics(result["label"], np.argmax(pred, -1), names)

  def write_files(self, out, result, scores, header, **context):
    names = list(scores["per_class"])
    report.labels_csv(out / report.PREDICTIONS, result, names)
    return report.classification_files(out, scores, header, names, self.name)


# --- the registry ----------------------------------------------------------------------------

TASKS: dict[str, Task] = {t.name: t for t in (Pretext(), Localize(), PointLoc(), Classify())}


def get(name: str) -> Task:
  """The task of ``config.task``; a ValueError names the known ones."""
  try:
    return TASKS[name]
  except KeyError:
    raise ValueError(f"unknown task {name!r}; expected one of {sorted(TASKS)}") from None


def model_config(
  config: ml_collections.ConfigDict, meta: Meta | None = None
) -> model_lib.NetworkConfig:
  """The network of a recipe: ``get(config.task).model_config(config, meta)``."""
  return get(config.task).model_config(config, meta)
