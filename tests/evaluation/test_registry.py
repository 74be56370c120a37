"""The controller registry: MPC entries come from the agent classes, observation keys are
checked against the env, constants have one home."""

import dataclasses
import subprocess
import sys

import pytest

from fbmpc_gym.agents import mpc
from fbmpc_gym.agents.baselines import ImpedanceController
from fbmpc_gym.agents.rl import ALGOS
from fbmpc_gym.evaluation import registry, studies
from fbmpc_gym.evaluation.registry import ControllerSpec, controller_names, resolve_controller
from fbmpc_gym.evaluation.studies import StudyConfig, run_study
from fakes import FakePolishingEnv, ZeroTorquePolicy


def test_mpc_entries_are_the_agents_formulations_with_their_observation_keys():
    agents = (mpc.ClassicalMPC, mpc.TorqueFeedbackMPC, mpc.ForceFeedbackMPC)
    assert registry.mpc_agent_classes() == list(agents)
    assert registry.MPC_CONTROLLERS == ("classical", "torque", "force") == StudyConfig("x").controllers
    for cls in agents:
        spec = resolve_controller(cls.formulation)
        assert (spec.name, spec.state_variant, spec.factory) == (cls.formulation, cls.formulation, cls)
        assert spec.observation_keys == cls.observation_keys
    assert resolve_controller("force").observation_keys == ("q", "dq", "force", "time")
    assert resolve_controller("torque").description == "Torque-feedback MPC"
    impedance = resolve_controller("impedance")
    assert impedance.factory is ImpedanceController and impedance.observation_keys == ("q", "dq", "time")
    assert controller_names()[-len(ALGOS):] == [f"{a}:..." for a in ALGOS]


def test_a_fourth_formulation_needs_only_its_agent_class(monkeypatch):
    class HybridMPC(mpc.ClassicalMPC):
        """Hybrid MPC: a made-up fourth formulation."""

        formulation = "force"  # an existing variant: the env has no fourth one
        observation_keys = ("q", "dq", "force", "time")

    HybridMPC.__module__ = mpc.__name__
    monkeypatch.setattr(mpc, "HybridMPC", HybridMPC, raising=False)
    assert registry.mpc_agent_classes()[-1] is HybridMPC
    spec = registry.mpc_spec(HybridMPC)
    assert (spec.name, spec.description, spec.observation_keys) == (
        "force", "Hybrid MPC", ("q", "dq", "force", "time"))


def test_spec_checks_the_observation_keys_against_the_env(tmp_path):
    spec = ControllerSpec("needs_tau", "torque", ZeroTorquePolicy, observation_keys=("q", "tau"))
    with pytest.raises(ValueError, match=r"^controller 'needs_tau' reads the observation keys "
                                         r"\['tau'\], which the env \(state_variant='classical'\) "
                                         r"does not provide: it needs state_variant='torque'$"):
        spec.build(FakePolishingEnv(state_variant="classical"))
    assert isinstance(spec.build(FakePolishingEnv(state_variant="torque")), ZeroTorquePolicy)
    # in a study, the mismatch is the run's recorded failure, before any step
    config = StudyConfig(out_dir=str(tmp_path), controllers=("needs_tau",), pid=(True,),
                         tilts=(0.0,), seeds=(0,), max_steps=10)
    outcome = run_study(config, specs={"needs_tau": spec}, progress=False,
                        env_factory=lambda s, pid, cfg: FakePolishingEnv(state_variant="classical"))
    assert outcome.n_failed == 1
    assert outcome.records[0]["reason"].startswith(
        "controller construction failed: ValueError: controller 'needs_tau' reads the observation keys")


def test_spec_rejects_bad_fields():
    with pytest.raises(ValueError, match=r"^state_variant must be one of \('classical', 'torque', 'force'\), got 'x'$"):
        ControllerSpec("a", "x", ZeroTorquePolicy)
    with pytest.raises(TypeError, match="observation_keys must be a tuple of str"):
        ControllerSpec("a", "classical", ZeroTorquePolicy, observation_keys="q")
    with pytest.raises(ValueError, match="unknown controller 'nope'; registered: \\['classical'"):
        resolve_controller("nope")


def test_the_registry_and_store_names_read_from_the_runner_are_deprecated():
    from fbmpc_gym.evaluation import store

    assert set(studies.__all__) == {"StudyConfig", "StudyOutcome", "check_same_study", "run_study",
                                    "write_study_outputs"}
    moved = [(name, module) for module in (registry, store) for name in module.__all__
             if name not in vars(studies)]  # the others are imported for the runner's own use
    assert {"register_controller", "read_records", "iter_run_results"} <= {n for n, _ in moved}
    for name, module in moved:
        with pytest.warns(DeprecationWarning, match=f"import it from {module.__name__}"):
            assert getattr(studies, name) is getattr(module, name), name
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        studies.nope


def test_specs_carry_their_sample_cost():
    from fbmpc_gym.evaluation.sample_cost import TUNING_SAMPLE_COSTS  # noqa: PLC0415

    for name in ("classical", "torque", "force", "impedance"):
        assert resolve_controller(name).sample_cost is TUNING_SAMPLE_COSTS[name], name
    assert resolve_controller("hold").sample_cost is None  # a smoke test, never made for the task
    # a configured variant runs the same weights: the same cost
    variant = resolve_controller("force").configured("force@horizon=1", agent_kwargs={"horizon": 1})
    assert variant.sample_cost is TUNING_SAMPLE_COSTS["force"]
    assert ControllerSpec("custom", "classical", ZeroTorquePolicy).sample_cost is None
    with pytest.raises(TypeError, match="sample_cost must be a SampleCost or None, got 5"):
        ControllerSpec("custom", "classical", ZeroTorquePolicy, sample_cost=5)


def test_a_trained_agent_spec_reads_its_cost_from_its_run_directory():
    pytest.importorskip("yaml")
    from fbmpc_gym.agents.rl import pretrained_dir, read_run_config  # noqa: PLC0415

    spec = resolve_controller("ppo:pretrained")
    trained = read_run_config(pretrained_dir("ppo_force"))["trained_env_steps"]
    assert (spec.sample_cost.env_steps, spec.sample_cost.lower_bound) == (trained, False)
    assert trained >= 2_000_000  # the plateau agent, not the 60k-step one of the v0 tables
    assert resolve_controller("ppo:pretrained/v0/ppo_torque").sample_cost.env_steps == 600_000


def test_sample_cost_of_a_saved_name():
    from fbmpc_gym.evaluation.sample_cost import TUNING_SAMPLE_COSTS  # noqa: PLC0415

    assert registry.sample_cost_of("torque") is TUNING_SAMPLE_COSTS["torque"]
    # an experiment's variant: the controller before the last '@'
    assert registry.sample_cost_of("force@horizon=1") is TUNING_SAMPLE_COSTS["force"]
    assert registry.sample_cost_of("zero") is None  # a custom spec of a test
    assert registry.sample_cost_of("ppo:/no/such/run") is None  # a run moved away
    assert registry.sample_cost_of("ppo:pretrained/v0/ppo_force@a-variant").env_steps == 600_000


def test_a_code_controller_carries_the_digest_of_its_default_settings(monkeypatch):
    from fbmpc_gym.agents.baselines import ImpedanceController, ImpedanceGains  # noqa: PLC0415
    from fbmpc_gym.agents.mpc import ForceFeedbackMPC, ForceFeedbackWeights  # noqa: PLC0415
    from fbmpc_gym.evaluation.registry import ConfiguredFactory, settings_digest  # noqa: PLC0415

    digests = {n: resolve_controller(n).settings_digest for n in ("classical", "torque", "force", "impedance")}
    assert all(len(d) == 64 for d in digests.values()) and len(set(digests.values())) == 4
    assert digests["force"] == settings_digest(ForceFeedbackMPC)
    # the same in another process: nothing in it depends on the process (no id-based repr)
    code = ("from fbmpc_gym.evaluation.registry import resolve_controller as r; "
            "print(' '.join(r(n).settings_digest for n in ('classical', 'torque', 'force', 'impedance')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split() == list(digests.values())
    # what a tuning ships counts: the class-level gains, a weight's default
    monkeypatch.setattr(ImpedanceController, "default_gains", ImpedanceGains(stiffness_xy=1000.0))
    assert settings_digest(ImpedanceController) != digests["impedance"]

    @dataclasses.dataclass(frozen=True)
    class Retuned(ForceFeedbackWeights):
        force: float = 1.0

    monkeypatch.setattr(ForceFeedbackMPC, "weights_class", Retuned)
    assert settings_digest(ForceFeedbackMPC) != digests["force"]
    monkeypatch.undo()
    assert settings_digest(ForceFeedbackMPC) == digests["force"]
    configured = resolve_controller("force").configured("force@horizon=1", agent_kwargs={"horizon": 1})
    assert configured.settings_digest == settings_digest(ConfiguredFactory(ForceFeedbackMPC, (("horizon", 1),)))
    assert configured.settings_digest != digests["force"]
    # not a class: a learned agent's loader has its model's digest instead
    assert settings_digest(lambda env: None) is None
