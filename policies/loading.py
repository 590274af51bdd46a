"""Load a policy for evaluation by name or path, all with SB3's ``predict``.

``load_policy("scripted", env)`` is the paper's controller, ``load_policy("scripted-rim", env)``
this project's rim-frame one (``policies.scripted``). ``load_policy("run/best_model.zip", env)``
is a residual model trained by ``avsi-train residual`` (or RL Zoo) wrapped as
:class:`ResidualModelPolicy`: given the *base* env's observation, it runs the residual's
step (:class:`~policies.residual_step.ResidualStep`, the one the training env ran: the
scripted controller, the residual observation, the composition), asks the model and
returns the *total* action. So ``eval.trial`` runs every policy on the plain
``AVSI/ShuntInsertion-v0`` env, and a scripted policy and a model are
interchangeable wherever ``predict`` is called.

What the model is besides its weights is a :class:`~policies.residual_spec.ResidualSpec`,
read from a JSON file beside it: ``<stem>.json`` (``best_model.json`` next to
``best_model.zip``), else ``config.json`` in its folder or the folder above
(``runs/NAME/config.json`` for checkpoints; an old one without the models' metadata gives
its recipe, ``env_id`` and ``env_kwargs``). Without one (an RL Zoo model) the defaults apply:
the task its action width implies and that task's alpha, with a warning. The metadata is
validated (``policies.metadata``): an unknown field, a wrong type or an out-of-range value is
refused with the file and field named.

Loading runs no code from the file (``policies.safe_load``): SB3's own ``load`` would
unpickle the zip's serialized entries; this one rebuilds them instead and reads tensors
with ``weights_only``. A shipped model (:data:`SHIPPED_MODELS`, by name or by its path)
and its metadata are also checked against ``policies/weights/MANIFEST.json`` (SHA-256).

A model trained on a stage drives only that stage (``ResidualSpec.stages``): a residual
learned on ``Insertion-v0`` adds nothing while a full trial is still dilating (the scripted
dilation runs alone), one learned on ``Dilation-v0`` drives PSM1 in the dilation
stage only. One whose spec has ``act_in`` (Table I experiments) adds nothing in any other
experiment: there the scripted controller runs alone, and the model is not asked.

Every policy is built for a :class:`~avsi_gym.policy_context.PolicyContext`; given an env,
the loader asks it for its context (``load_policy("scripted", env)`` works as it always
has). A model whose residual observes a sensor the context lacks, or refuses as privileged
(the dVRK runner's), is a :class:`PolicyLoadError` naming each one; a loaded policy's
``privileged_sensors`` names those it reads that only the simulator has.
"""

from __future__ import annotations

import hashlib
import io
import json
import warnings
import zipfile
from dataclasses import replace
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from avsi_gym.motion import ARM_ACTION_DIM
from avsi_gym.policy_context import PolicyContext, policy_context
from avsi_gym.safe_load import IntegrityError, read_shipped
from policies.metadata import validate_metadata
from policies.residual_spec import TASK_STAGES, ResidualSpec, SpecError
from policies.residual_step import MissingSensor, ResidualStep
from policies.safe_load import PolicyLoadError, load_sb3_model
from policies.scripted import CONTROLLERS, TRACKED_CONTROLLERS, ScriptedConfig, ScriptedPolicy, controller_config
from policies.shipped import FORMER_FILES, RETIRED_MODELS, SHIPPED_MODELS, WEIGHTS

DEMO_PREFIX = "demo:"
"""``demo:NAME`` is the hand-written residual NAME of ``policies.demonstrations`` (e.g.
``demo:slack_for_wide_screw``), run like a trained model."""


def load_policy(path_or_name: str | Path, env: PolicyContext | gym.Env, config: ScriptedConfig | None = None):
    """A policy with SB3's ``predict`` for ``env``: a :class:`~avsi_gym.policy_context.PolicyContext`
    (the hardware runner's) or an AVSI env, for its own context.

    ``"scripted"`` / ``"scripted-rim"``: :class:`ScriptedPolicy` with ``config`` in that
    controller's frame (:data:`~policies.scripted.CONTROLLERS`); ``"scripted-tracked"``: the paper's
    controller correcting its insertion by the camera tool tracker's ``shunt_grasp``
    (:data:`~policies.scripted.TRACKED_CONTROLLERS`; the env must have ``tool_tracking="network"``). A name in
    :data:`SHIPPED_MODELS` or a path to an SB3 ``.zip``: :class:`ResidualModelPolicy`
    on top of the scripted controller with ``config`` (the table's ablations);
    ``"demo:NAME"`` (:data:`DEMO_PREFIX`): the same with a hand-written residual.
    Raises ``FileNotFoundError`` (missing file) or :class:`PolicyLoadError` (not a
    readable SB3 model, unknown algorithm, spaces that do not fit ``env``, sensors its context
    lacks or refuses).
    """
    name = str(path_or_name)
    env = policy_context(env)
    if name in CONTROLLERS:
        frame = CONTROLLERS[name]
        return ScriptedPolicy.for_env(env, replace(config, frame=frame) if config else controller_config(name))
    if name in TRACKED_CONTROLLERS:
        base = TRACKED_CONTROLLERS[name]
        cfg = replace(config or controller_config(base), frame=CONTROLLERS[base], tracked=True)
        try:
            return ScriptedPolicy.for_env(env, cfg)
        except ValueError as exc:
            raise PolicyLoadError(f"{name}: {exc}") from None
    if name.startswith(DEMO_PREFIX):
        from policies.demonstrations import demonstration_policy

        try:
            rule, spec = demonstration_policy(name[len(DEMO_PREFIX) :])
        except ValueError as exc:
            raise PolicyLoadError(f"{path_or_name}: {exc}") from None
        return ResidualModelPolicy(rule, env, spec, config, source=name)
    path = _resolve(path_or_name)
    meta = read_metadata(path)
    model = _load_model(path, meta)
    return ResidualModelPolicy(model, env, model_spec(meta, model, path), config, source=path)


SENSING_OPTIONS = ("tool_tracking",)
"""Env options that decide how a policy's sensors measure (not the scene): a model trained with
``tool_tracking="network"`` observes the camera tool tracker and must be evaluated with it."""


def sensing_options(path_or_name: str | Path) -> dict[str, Any]:
    """The env options a policy's sensors need (:data:`SENSING_OPTIONS`): the tracked controllers'
    camera tool tracker, a model's from its metadata's ``env_kwargs``; {} for the rest."""
    name = str(path_or_name)
    if name in TRACKED_CONTROLLERS:
        return {"tool_tracking": "network"}
    if name in CONTROLLERS or name.startswith(DEMO_PREFIX):
        return {}
    kwargs = read_metadata(_resolve(path_or_name)).get("env_kwargs", {})
    return {k: kwargs[k] for k in SENSING_OPTIONS if k in kwargs}


def _resolve(path_or_name: str | Path) -> Path:
    name = str(path_or_name)
    if name in SHIPPED_MODELS:
        path = SHIPPED_MODELS[name]
        if not path.is_file():
            raise FileNotFoundError(
                f"the shipped model {name!r} is not there ({path}); train one with its recipe "
                f"'avsi-train residual --hyperparams train/hyperparams/{name}.yml ... --out runs/NAME' "
                f"and copy runs/NAME/best_model.zip and best_model.json to {path} and {path.with_suffix('.json')}"
            )
        return path
    known = ", ".join([*CONTROLLERS, *TRACKED_CONTROLLERS, *SHIPPED_MODELS, f"{DEMO_PREFIX}NAME"])
    if name in RETIRED_MODELS:
        raise FileNotFoundError(f"{name!r} is no longer shipped (docs/history/residual.md records it); "
                                f"the policies are: {known}")  # fmt: skip
    path = Path(name)
    if not path.is_file():
        renamed = _renamed(path)
        if renamed is not None:
            return renamed
        raise FileNotFoundError(f"policy file not found: {path} (nor is it a known name: {known})")
    return path


def _renamed(path: Path) -> Path | None:
    """The shipped model a path to its former file in ``policies/weights`` names (one naming scheme
    since: a model's file is its name), or None."""
    if path.suffix != ".zip" or path.stem not in FORMER_FILES or path.parent.resolve() != WEIGHTS.resolve():
        return None
    return SHIPPED_MODELS[FORMER_FILES[path.stem]]


def read_metadata(path: Path) -> dict[str, Any]:
    """The JSON beside a model (see the module docstring), validated, or {} when there is none."""
    for candidate in (path.with_suffix(".json"), path.parent / "config.json", path.parent.parent / "config.json"):
        if candidate.is_file():
            try:
                data = json.loads(_read(candidate))
            except (json.JSONDecodeError, UnicodeDecodeError) as exc:
                raise PolicyLoadError(f"{candidate}: the metadata of {path} is not valid JSON ({exc})") from None
            if candidate.name == "config.json" and isinstance(data, dict):
                # A run's config.json keeps the models' metadata under "residual_meta"; an older one
                # without it has the run's own fields, of which the algorithm and the recipe describe the model.
                data = data["residual_meta"] if "residual_meta" in data else {
                    k: data[k] for k in ("algo", "env_id", "env_kwargs") if k in data}  # fmt: skip
            return validate_metadata(data, f"{candidate} (the metadata of {path.name})")
    return {}


def model_spec(meta: dict[str, Any], model, source: Path | str) -> ResidualSpec:
    """The spec of a model with this (validated) metadata; the task, when it names none, from the
    model's action width (7: one arm, the dilation; else the insertion). Warns when the metadata
    describes no residual (an RL Zoo model): the task's defaults then apply."""
    try:
        return _spec_for_width(meta, _action_width(model), str(source))
    except SpecError as exc:
        raise PolicyLoadError(str(exc)) from None


def _spec_for_width(meta: dict[str, Any], width: int, source: str) -> ResidualSpec:
    residual = meta.get("residual", meta)
    hint = "dilation" if residual.get("action_dims") is None and width == ARM_ACTION_DIM else "insertion"
    spec = ResidualSpec.from_json(meta, source, task=hint)
    if "alpha" not in residual and "env_kwargs" not in meta:
        warnings.warn(f"{source}: no metadata beside it; assuming the default alpha and task {spec.task!r}",
                      stacklevel=4)  # fmt: skip
    return spec


def _action_width(model) -> int:
    shape = getattr(model.action_space, "shape", None) or (0,)
    return int(shape[0])


def is_shipped(path: Path) -> bool:
    """Whether ``path`` is one of :data:`SHIPPED_MODELS` or the metadata beside one (however it is named)."""
    shipped = {p.resolve() for model in SHIPPED_MODELS.values() for p in (model, model.with_suffix(".json"))}
    return path.resolve() in shipped


def _read(path: Path) -> bytes:
    """A file's bytes; a shipped one's checked against its manifest (read once: what is checked is what is used)."""
    if not is_shipped(path):
        return path.read_bytes()
    try:
        return read_shipped(path)
    except IntegrityError as exc:
        raise PolicyLoadError(str(exc)) from None


def detect_algo(path: Path, content: bytes | None = None) -> str:
    """``"sac"``, ``"td3"`` or ``"ppo"`` from what an SB3 zip holds (``content``: its bytes, if read already)."""
    try:
        with zipfile.ZipFile(io.BytesIO(content) if content is not None else path) as z:
            names = set(z.namelist())
            data = json.loads(z.read("data")) if "data" in names else None
    except (zipfile.BadZipFile, OSError, json.JSONDecodeError, UnicodeDecodeError, EOFError) as exc:
        raise PolicyLoadError(f"{path}: not a readable SB3 model zip (truncated or corrupt: {exc})") from None
    if data is None:
        # A truncated SB3 zip can still open: the torch archive inside it has its own directory.
        raise PolicyLoadError(f"{path}: not a complete SB3 model zip (truncated or corrupt: no 'data' entry)")
    if not isinstance(data, dict):
        raise PolicyLoadError(f"{path}: its 'data' entry is a JSON {type(data).__name__}, not an object")
    # Each algorithm saves attributes only it has.
    if "policy_delay" in data:
        return "td3"
    if "target_entropy" in data:
        return "sac"
    if "clip_range" in data:
        return "ppo"
    raise PolicyLoadError(f"{path}: an SB3 model of an algorithm other than SAC, TD3 or PPO")


_MODEL_CACHE: dict[tuple[str, str, str], Any] = {}


def _load_model(path: Path, meta: dict[str, Any]):
    """The SB3 model in ``path``, loaded without running code from it (``policies.safe_load``);
    cached per content and metadata: Table I loads it once per trial."""
    classes = ("sac", "td3", "ppo")
    content = _read(path)
    algo = (meta.get("algo") or detect_algo(path, content)).lower()
    if algo not in classes:
        raise PolicyLoadError(f"{path}: unknown algorithm {algo!r} in its metadata (known: {', '.join(classes)})")
    key = (hashlib.sha256(content).hexdigest(), algo, json.dumps(meta, sort_keys=True))
    if key not in _MODEL_CACHE:
        detect_algo(path, content)  # a clear message for a corrupt zip before the loader's own

        def spec_for(width: int) -> ResidualSpec | None:  # the observation bounds; refusals come after the load
            try:
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    return _spec_for_width(meta, width, str(path))
            except SpecError:
                return None

        _MODEL_CACHE[key] = load_sb3_model(path, content, algo, spec_for)
    return _MODEL_CACHE[key]


class ResidualModelPolicy:
    """A trained (or hand-written) residual on top of the scripted controller; ``predict`` as SB3's.

    Takes base-env observations (38) and returns total actions for the base env, by the
    residual's :class:`~policies.residual_step.ResidualStep` (``step``). ``env``: the context it
    is built for (or an env, for its context); ``spec``: what the residual is; ``config``: the
    controller's ablation for this run (Table I's experiment), its tuning otherwise the spec's.
    """

    def __init__(self, model, env: PolicyContext | gym.Env, spec: ResidualSpec, config: ScriptedConfig | None = None,
                 source: Path | str = "<model>") -> None:  # fmt: skip
        self.model, self.spec, self.source = model, spec, Path(source)
        context = policy_context(env)
        _check_spaces(model, spec, context.action_dim, self.source)
        # The table's ablation (config) decides dilate/screw; the rest of the tuning is the training's.
        trained = spec.scripted_config
        base_config = replace(trained, dilate=config.dilate, screw=config.screw) if config else trained
        try:
            self.step = ResidualStep(spec, context, base_config, source=str(self.source))
        except MissingSensor as exc:
            raise PolicyLoadError(str(exc)) from None

    # The step's live state, by the names evaluation code reads.
    scripted = property(lambda self: self.step.scripted)
    path = property(lambda self: self.step.path)
    acting = property(lambda self: self.step.acting)
    measured = property(lambda self: self.step.measured_offsets())
    privileged_sensors = property(lambda self: self.step.privileged_sensors, doc="The privileged sensors it reads in its context.")

    def predict(self, observation, state=None, episode_start=None, deterministic: bool = True):
        obs = np.asarray(observation, dtype=np.float64)
        single = obs.ndim == 1
        base = self.step.control(obs[None] if single else obs, episode_start)
        if not self.step.acting:  # an experiment outside its act_in: the controller alone, nothing to measure or ask
            return (base[0] if single else base), None
        residual, _ = self.model.predict(self.step.features(), deterministic=deterministic)
        total = self.step.act(np.array(residual, dtype=np.float32, ndmin=2))
        return (total[0] if single else total), None

    def reset(self) -> None:
        self.step.reset()


def _check_spaces(model, spec: ResidualSpec, n_env: int, source: Path) -> None:
    """Refuse a model whose spaces are not those of ``spec``'s residual, or a residual wider than the env."""
    act, obs = model.action_space, model.observation_space
    if not isinstance(act, gym.spaces.Box) or len(act.shape) != 1:
        raise PolicyLoadError(f"{source}: action space {act} is not a flat Box residual")
    if act.shape != (len(spec.action_dims),):
        if spec.compact_action:
            raise PolicyLoadError(f"{source}: action space {act} does not fit its metadata's action_dims {list(spec.action_dims)}")
        raise PolicyLoadError(f"{source}: action space {act} is not a residual of its task's whole arms "
                              f"({spec.task!r}: {spec.n_action} = {ARM_ACTION_DIM} per arm)")  # fmt: skip
    if spec.n_action > n_env:
        raise PolicyLoadError(f"{source}: a residual for {spec.n_action} action dimensions cannot drive this env's {n_env}")
    expected = spec.observation_space().shape
    if obs.shape != expected:
        raise PolicyLoadError(
            f"{source}: observation space shape {obs.shape} does not match the residual observation {expected} "
            f"(the {spec.describe_observation()} entries its metadata describes); "
            "was it trained on a residual env (AVSI/...Residual-v0) with this metadata?"
        )


__all__ = ["DEMO_PREFIX", "PolicyLoadError", "ResidualModelPolicy", "SHIPPED_MODELS", "TASK_STAGES", "detect_algo",
           "is_shipped", "load_policy", "model_spec", "read_metadata"]  # fmt: skip
