"""One residual specification (``policies.residual_spec``), its observation registry
(``policies.residual_features``) and its step (``policies.residual_step``): the spec round-trips
through JSON, reads every shipped model's and old run's metadata and names a bad key; the
registry alone lays out the observation; the wrapper and a loaded model take the same step."""

from __future__ import annotations

import json
import re

import gymnasium as gym
import numpy as np
import pytest

import avsi_gym  # noqa: F401  (registers the env ids)
from avsi_gym.envs.observation import OBS_DIM
from avsi_gym.envs.reward import RewardWeights
from policies import residual_features as features
from policies.loading import SHIPPED_MODELS, PolicyLoadError, ResidualModelPolicy, load_policy, read_metadata
from policies.residual import ResidualWrapper
from policies.residual_spec import INSERTION_ALPHA, RESIDUAL_OPTIONS, ResidualSpec, SpecError
from policies.residual_step import ResidualStep
from policies.scripted import LEGACY_FRAME, ScriptedConfig, experiment_config

ORACLE = {"perception": "oracle"}
EVERYTHING = {"observe_forces": True, "observe_plan": True, "observe_tool_offset": True, "observe_jaw_offset": True,
              "accumulate": True}  # fmt: skip


def specs() -> list[ResidualSpec]:
    """Specs over every field."""
    return [
        ResidualSpec(),
        ResidualSpec(task="dilation", alpha=(0.5,) * 7, observe=("forces",), deadband=0.1),
        ResidualSpec.from_options("full", compact_action=True, alpha=[0.15, 0, 0, 0, 0, 0, 0] * 2, act_in="dilation_screw",
                                  scripted_config={"frame": "rim", "screw_steps": 4}, **EVERYTHING),  # fmt: skip
        ResidualSpec(task="insertion", action_dims=(9, 0), ablation_fraction=0.6, reward="sparse",
                     reward_weights=RewardWeights(time=0.0), observe=("jaw_offset", "plan")),  # fmt: skip
    ]


@pytest.mark.parametrize("spec", specs(), ids=lambda s: s.task)
def test_a_spec_round_trips_through_json_exactly(spec):
    data = spec.to_json()
    assert ResidualSpec.from_json(data) == spec
    assert ResidualSpec.from_json(json.dumps(data)) == spec  # through the text a metadata file holds
    assert ResidualSpec.from_json({"algo": "sac", "residual": data}) == spec  # a best_model.json
    assert ResidualSpec.from_json({"residual_meta": {"residual": data}}) == spec  # a run's config.json
    assert list(data) == ["alpha", "reward", "reward_weights", "scripted_config", "task", "observe_forces",
                          "action_dims", "ablation_fraction", "accumulate", "deadband", "observe_plan",
                          "observe_tool_offset", "act_in", "observe_jaw_offset"]  # fmt: skip


def test_the_constructor_normalises_so_equal_residuals_are_equal():
    a = ResidualSpec(task="full", alpha=0.2, observe=("plan", "forces", "plan"))
    b = ResidualSpec(task="full", alpha=[0.2] * 14, action_dims=tuple(range(14)), observe=("forces", "plan"))
    assert a == b and a.observe == ("forces", "plan") and not a.compact_action
    assert ResidualSpec(task="insertion").alpha == tuple(np.float32(INSERTION_ALPHA).tolist())
    assert ResidualSpec(task="full").stages == ("dilation", "insertion", "release") and ResidualSpec().n_action == 14
    for bad, message in [({"task": "dilate"}, "task must be one of"), ({"alpha": [0.1] * 5}, "alpha must be"),
                         ({"action_dims": (0, 0)}, "action_dims must be distinct"), ({"deadband": 1.0}, "deadband"),
                         ({"act_in": ()}, "act_in must name"), ({"observe": ("wind",)}, "observe must name"),
                         ({"task": "dilation", "ablation_fraction": 0.5}, "dilation stage has no ablation"),
                         ({"reward": "dense"}, "reward must be one of")]:  # fmt: skip
        with pytest.raises(ValueError, match=message):
            ResidualSpec(**bad)


@pytest.mark.parametrize("name", sorted(SHIPPED_MODELS))
def test_from_json_reads_every_shipped_models_metadata_its_residual_block_and_its_env_kwargs(name):
    meta = json.loads(SHIPPED_MODELS[name].with_suffix(".json").read_text())
    spec = ResidualSpec.from_json(meta)
    assert spec == ResidualSpec.from_json(meta["residual"]) == ResidualSpec.from_recipe(meta["env_id"], meta["env_kwargs"])
    assert spec.scripted_config.frame == LEGACY_FRAME  # trained before the paper's controller: the metadata names none
    # What the shipped model was trained on is what the registry lays out (the loader checks the model's spaces).
    model = load_policy(name, gym.make("AVSI/ShuntInsertion-v0", **ORACLE)).model
    assert model.observation_space.shape == spec.observation_space().shape
    assert model.action_space.shape == spec.action_space().shape


def test_from_json_reads_old_run_folders_and_older_files_with_their_defaults(tmp_path):
    # An old run's config.json, from before it kept the models' metadata: its recipe.
    run = tmp_path / "run"
    (run / "checkpoints").mkdir(parents=True)
    recipe = {"alpha": [0.15] + [0] * 13, "compact_action": True, "accumulate": True, "perception": "oracle"}
    (run / "config.json").write_text(json.dumps({"algo": "sac", "env_id": "AVSI/InsertionResidual-v0", "n_envs": 2,
                                                 "env_kwargs": recipe, "resumes": 0}))  # fmt: skip
    meta = read_metadata(run / "checkpoints" / "model_100_steps.zip")
    spec = ResidualSpec.from_json(meta)
    assert spec.task == "insertion" and spec.action_dims == (0,) and spec.accumulate
    assert spec.scripted_config == ScriptedConfig(frame=LEGACY_FRAME)
    # The first release's flat file (no action_dims, no options) and a bare one with the task from the model.
    flat = {"algo": "sac", "alpha": 0.2, "task": "dilation", "timesteps": 10}
    assert ResidualSpec.from_json(flat) == ResidualSpec(task="dilation", alpha=0.2, scripted_config={"frame": "rim"})
    assert ResidualSpec.from_json({}, task="insertion").alpha == ResidualSpec(task="insertion").alpha
    # An insertion recipe on an env that never dilates gets the no-dilation controller, as the wrapper gives it.
    no_dilation = ResidualSpec.from_recipe("AVSI/InsertionResidual-v0", {"dilate": False})
    assert no_dilation.scripted_config == experiment_config("no_dilation", ScriptedConfig(frame=LEGACY_FRAME))


@pytest.mark.parametrize("data, message", [
    ({"residual": {"task": "full", "alhpa": 0.2}}, r"src: unknown metadata field\(s\) residual\.alhpa"),
    ({"residual": {"task": "full", "alpha": [0.1] * 5}}, r"src: metadata field residual\.alpha: alpha must be"),
    ({"residual": {"task": "full", "observe_plan": 1}}, r"src: metadata field residual\.observe_plan must be true or false"),
    ({"residual": {"task": "full", "scripted_config": {"tilted": 1}}}, r"residual\.scripted_config\.tilted"),
    ({"residual": {"task": "dilation", "action_dims": [7]}}, r"metadata field residual\.action_dims: action_dims must be"),
    ({"residual": {"alpha": 0.2}}, r"src: metadata field residual\.task is missing"),
    ({"env_id": "AVSI/Insertion-v0", "env_kwargs": {}}, r"src: 'AVSI/Insertion-v0' is not a residual env id"),
    ({"env_id": "AVSI/InsertionResidual-v0", "env_kwargs": {"deadband": 2}}, r"src: env_kwargs of .*deadband"),
    ("[1, 2", r"src: not JSON"),
])  # fmt: skip
def test_from_json_refuses_a_bad_key_naming_it(data, message):
    with pytest.raises(SpecError, match=message):
        ResidualSpec.from_json(data, "src")


def test_the_registry_alone_lays_out_the_observation():
    spec = ResidualSpec.from_options("full", **EVERYTHING)
    layout = spec.layout()
    assert list(layout) == [f.name for f in features.FEATURES]  # everything observed: the registry's order
    assert [(s.start, s.stop) for s in layout.values()] == [(0, 38), (38, 52), (52, 54), (54, 56), (56, 59),
                                                            (59, 62), (62, 68)]  # fmt: skip
    assert spec.observation_space().shape == (features.observation_size(spec),) == (68,)
    assert list(ResidualSpec(task="dilation").layout()) == ["base", "scripted_action"]
    rng = np.random.default_rng(0)
    parts = {name: rng.normal(size=(3, s.stop - s.start)) for name, s in layout.items()}
    obs = spec.join(parts)
    view = spec.view(obs)
    for name, rows in parts.items():
        np.testing.assert_array_equal(getattr(view, name), rows)  # view is join's inverse
    np.testing.assert_array_equal(view.path_offset_of("psm2"), parts["path_offset"][:, 3:])
    np.testing.assert_array_equal(view.base_field("shunt_od"), parts["base"][:, 36:37])
    np.testing.assert_array_equal(view.si("tool_offset"), parts["tool_offset"] * 0.01)
    with pytest.raises(AttributeError, match=r"does not observe forces \(observe_forces=False\)"):
        ResidualSpec().view(np.zeros(OBS_DIM + 14)).forces
    with pytest.raises(ValueError, match="joins"):
        spec.join({"base": parts["base"]})
    # Every option of the registry is a residual option, and the wrapper's docstring table is the registry's.
    assert {f.option for f in features.FEATURES if f.option} <= set(RESIDUAL_OPTIONS)
    assert features.observation_table() in ResidualWrapper.__doc__.replace("\n    ", "\n")


def test_the_wrapper_and_a_loaded_model_take_one_step_gated_by_stage_in_both():
    """A residual learned on the insertion, on a full trial, adds nothing in the dilation stage:
    its step gates by the spec's stages, in the wrapper (on its own env every stage is its) as in
    the loaded model. The wrapper's step is a ResidualStep of its spec."""
    spec = ResidualSpec.from_options("insertion", alpha=[0.0] * 7 + [0.2] * 3 + [0.0] * 4, compact_action=True)
    env = gym.make("AVSI/ShuntInsertion-v0", **ORACLE)
    step = ResidualStep(spec, env)
    obs, _ = env.reset(seed=1)
    base = step.control(obs, [True])
    assert np.array_equal(step.act(np.ones(3, np.float32)), base)  # the dilation: not its stage
    push = ResidualModelPolicy(_Constant(spec, 1.0), env, spec)
    while env.unwrapped.stage == "dilation":
        action, _ = push.predict(obs, episode_start=[False])
        obs, *_ = env.step(action)
    step.control(obs, [False])
    assert not np.array_equal(step.act(np.ones(3, np.float32)), step.base_action[0])  # the insertion: it acts
    wrapped = gym.make("AVSI/InsertionResidual-v0", dilate=False, alpha=spec.alpha, compact_action=True, **ORACLE)
    assert isinstance(wrapped.get_wrapper_attr("residual_step"), ResidualStep)
    assert wrapped.get_wrapper_attr("residual_spec").stages == spec.stages
    env.close(), wrapped.close()


class _Constant:
    """A residual model that always outputs ``value``."""

    def __init__(self, spec: ResidualSpec, value: float) -> None:
        self.action_space, self.observation_space, self.value = spec.action_space(), spec.observation_space(), value

    def predict(self, obs, deterministic=True):
        return np.full((len(obs), self.action_space.shape[0]), self.value, np.float32), None


def test_a_refusal_names_every_sensor_the_residual_needs():
    from avsi_gym.dvrk.runner import trial_context

    spec = ResidualSpec.from_options("full", **EVERYTHING)
    context = trial_context(0.008, 0.04)
    with pytest.raises(PolicyLoadError, match=r"src: the model observes grip forces, PSM2's measured tool offset and "
                                              r"PSM1's measured jaw offset, and the dVRK runner cannot provide grip forces, "
                                              r"PSM2's measured tool offset or PSM1's measured jaw offset \(it has no "
                                              r"sensor grip_forces or tool_offset or jaw_offset\); "
                                              r".*measured_cf.*camera tool tracker measures both"):  # fmt: skip
        ResidualModelPolicy(_Constant(spec, 0.0), context, spec, source="src")


def test_the_command_lines_name_only_the_shipped_models():
    from deploy.run import _POLICY_HELP
    from eval.table1 import build_parser

    table1_help = next(a.help for a in build_parser()._actions if "--policy" in a.option_strings)
    for text in (_POLICY_HELP, table1_help):
        assert set(re.findall(r"\bresidual(?:_v\d+)?\b", text)) == set(SHIPPED_MODELS), text
