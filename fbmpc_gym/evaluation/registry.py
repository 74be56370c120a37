"""The controller registry of the study harness: a name maps to how to build the controller.

A name maps to a :class:`ControllerSpec` (the env's ``state_variant``, a ``factory(env) ->
policy`` and the observation keys the policy reads). Built in:

* one entry per MPC formulation, made from the agent classes of :mod:`fbmpc_gym.agents.mpc`
  (their ``formulation`` and ``observation_keys``): ``classical``, ``torque``, ``force``. A
  new ``MPCAgent`` subclass there with its own ``formulation`` is registered without an edit
  here;
* ``impedance``: the Cartesian impedance baseline;
* ``hold``: gravity compensation and a joint PD that never touches the table (a seconds-long
  smoke test of the harness);
* the prefixes ``sac:``, ``td3:``, ``ppo:`` (one per :data:`fbmpc_gym.agents.rl.ALGOS`): a
  trained stable-baselines3 run, ``"sac:models/sac"``.

Each entry carries its sample cost (:attr:`ControllerSpec.sample_cost`, the env steps spent to
make it; :mod:`fbmpc_gym.evaluation.sample_cost`): the tuning of the MPCs and the impedance
baseline, the training read from a trained run's directory, None for the others.

:func:`register_controller` adds a plain name, :func:`register_controller_prefix` a builder of
parametrised names ``"<prefix>:<argument>"``.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import inspect
import re
from typing import Any, Callable, Iterable, Mapping

import gymnasium as gym

from fbmpc_gym import ENV_ID
from fbmpc_gym.agents import mpc
from fbmpc_gym.agents.baselines import ImpedanceController
from fbmpc_gym.agents.rl import ALGOS, MissingExtraError, SB3PolicyLoader
from fbmpc_gym.envs import STATE_VARIANTS
from fbmpc_gym.evaluation.episodes import Policy
from fbmpc_gym.evaluation.sample_cost import TUNING_SAMPLE_COSTS, SampleCost, training_sample_cost
from fbmpc_gym.agents.baselines import JointPDPolicy
from fbmpc_gym.validation import check_choice

__all__ = [
    "MPC_CONTROLLERS",
    "ControllerSpec",
    "ConfiguredFactory",
    "register_controller",
    "register_controller_prefix",
    "resolve_controller",
    "controller_names",
    "sample_cost_of",
    "make_study_env",
    "check_compile_cache",
    "settings_digest",
]

PolicyFactory = Callable[[Any], Policy]


@dataclasses.dataclass(frozen=True)
class ControllerSpec:
    """How to build one controller for a study.

    The factory must be picklable (a module-level function or class) when the study uses a
    process pool.
    """

    name: str
    """Name used in file names, tables and figures."""
    state_variant: str
    """The env's observation variant the controller needs (one of the env's
    ``STATE_VARIANTS``)."""
    factory: PolicyFactory
    """``factory(env) -> policy``; the policy has ``predict(obs, state, episode_start,
    deterministic)``."""
    env_kwargs: tuple[tuple[str, Any], ...] = ()
    """Extra keyword arguments for the env constructor, as (name, value) pairs."""
    description: str = ""
    """One line for humans."""
    observation_keys: tuple[str, ...] = ()
    """The observation entries the policy reads, checked against the env by :meth:`build`
    (empty: not declared, not checked)."""
    sample_cost: SampleCost | None = None
    """The env steps (2 ms each) spent to make the controller: its tuning or its training
    (:mod:`fbmpc_gym.evaluation.sample_cost`); None when unknown. :meth:`configured` keeps it:
    a variant runs the same weights."""
    model_digest: str | None = None
    """A learned agent's model file, by its SHA-256 (hex): a study refuses to resume saved runs
    of the same name made with another model (``ppo:pretrained`` after a new agent shipped).
    None: the controller is its code."""
    settings_digest: str | None = None
    """A controller of code (the MPCs, the impedance baseline, ``hold``): its default settings,
    by :func:`settings_digest`; a study refuses to resume saved runs of the same name made with
    other defaults (a new tuning shipped). None: not known (a learned agent, a custom factory)."""

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name:
            raise ValueError(f"name must be a non-empty str, got {self.name!r}")
        check_choice("state_variant", self.state_variant, STATE_VARIANTS)
        if not callable(self.factory):
            raise TypeError(f"factory must be callable factory(env) -> policy, got {self.factory!r}")
        if isinstance(self.observation_keys, str) or not all(
                isinstance(k, str) for k in self.observation_keys):
            raise TypeError(f"observation_keys must be a tuple of str, got {self.observation_keys!r}")
        if self.sample_cost is not None and not isinstance(self.sample_cost, SampleCost):
            raise TypeError(f"sample_cost must be a SampleCost or None, got {self.sample_cost!r}")

    def build(self, env: Any) -> Policy:
        """The policy for ``env``: ``factory(env)``, after checking that the env's observation
        holds every key in :attr:`observation_keys`.

        :raises ValueError: naming the missing keys and the env's state variant.
        """
        spaces = getattr(env.observation_space, "spaces", None)
        if self.observation_keys and spaces is not None:
            missing = [k for k in self.observation_keys if k not in spaces]
            if missing:
                variant = getattr(env.unwrapped, "state_variant", None)
                raise ValueError(
                    f"controller {self.name!r} reads the observation keys {missing}, which the "
                    f"env (state_variant={variant!r}) does not provide: it needs "
                    f"state_variant={self.state_variant!r}"
                )
        return self.factory(env)

    def configured(self, name: str, *, env_kwargs: Mapping[str, Any] | None = None,
                   agent_kwargs: Mapping[str, Any] | None = None) -> "ControllerSpec":
        """This controller under another name, with more env keyword arguments (merged over
        :attr:`env_kwargs`) and keyword arguments for its factory, e.g. the MPC's
        ``horizon=1`` or the force-feedback MPC's model ``contact_stiffness=300.0`` (N/m).

        :raises ValueError: if the factory accepts none of some ``agent_kwargs``, naming them
            and the parameters it does accept.
        """
        agent = dict(agent_kwargs or {})
        factory = self.factory
        if agent:
            _check_factory_kwargs(self.name, factory, agent)
            factory = ConfiguredFactory(factory, tuple(sorted(agent.items())))
        env = {**dict(self.env_kwargs), **dict(env_kwargs or {})}
        digest = settings_digest(factory) if self.settings_digest is not None else None
        return dataclasses.replace(self, name=name, factory=factory, env_kwargs=tuple(env.items()),
                                   settings_digest=digest)


@dataclasses.dataclass(frozen=True)
class ConfiguredFactory:
    """``factory(env, **kwargs)`` as a picklable value that compares by its contents, so that
    a study's worker reuses one policy for every run of the same configured controller."""

    factory: PolicyFactory
    """The controller's own factory (e.g. an MPC agent class)."""
    kwargs: tuple[tuple[str, Any], ...]
    """Keyword arguments of the factory, as sorted (name, value) pairs."""

    def __call__(self, env: Any) -> Policy:
        """The policy for ``env``."""
        return self.factory(env, **dict(self.kwargs))


def _unwrapped(factory: Any) -> tuple[Any, dict[str, Any]]:
    """The factory under (nested) :class:`ConfiguredFactory` layers and their merged keyword
    arguments, the outer layer's winning."""
    kwargs: dict[str, Any] = {}
    while isinstance(factory, ConfiguredFactory):
        kwargs = {**dict(factory.kwargs), **kwargs}
        factory = factory.factory
    return factory, kwargs


def _constructors(cls: type) -> list[tuple[type, inspect.Signature]]:
    """The classes along ``cls``'s MRO that define ``__init__`` (``object`` left out), with
    its signature, most derived first."""
    return [(k, inspect.signature(vars(k)["__init__"])) for k in cls.__mro__
            if "__init__" in vars(k) and k is not object]


def _accepted_kwargs(factory: Any) -> set[str] | None:
    """The keyword arguments ``factory`` takes; None if it takes any. A class passing
    ``**kwargs`` on to its base's ``__init__`` (the MPC agents) is followed down its MRO."""
    signatures = []
    if isinstance(factory, type):
        signatures = [signature for _, signature in _constructors(factory)]
    else:
        try:
            signatures = [inspect.signature(factory)]
        except (TypeError, ValueError):  # no signature: let the call decide
            return None
    names: set[str] = set()
    for signature in signatures:
        kinds = {p.kind for p in signature.parameters.values()}
        names |= {n for n, p in signature.parameters.items() if n not in ("self", "env") and p.kind in
                  (inspect.Parameter.KEYWORD_ONLY, inspect.Parameter.POSITIONAL_OR_KEYWORD)}
        if inspect.Parameter.VAR_KEYWORD not in kinds:
            return names
    return None


def _check_factory_kwargs(name: str, factory: Any, kwargs: Mapping[str, Any]) -> None:
    accepted = _accepted_kwargs(factory)
    unknown = sorted(set(kwargs) - accepted) if accepted is not None else []
    if unknown:
        raise ValueError(
            f"agent options {unknown} do not apply to controller {name!r}: it accepts "
            f"{sorted(accepted) or 'no options'}"
        )


def settings_digest(factory: Any) -> str | None:
    """The SHA-256 (hex) of what a controller class is built with by default: its class-level
    settings (every public attribute that is a dataclass value, e.g. ``default_estimator``,
    ``default_touch``, ``default_circle_reference``, ``default_gains``, and the defaults of a
    dataclass type it names, e.g. ``weights_class``), its name and its constructors' parameters
    and defaults along its MRO, and the keyword arguments of a (nested) :class:`ConfiguredFactory`.
    So a new tuning changes it, and so does a new constructor parameter or class-level setting.
    Defaults made inside a constructor (the MPC's ``SQPOptions()`` for ``solver_options=None``)
    and the code are not covered: one study directory per code version.

    :return: the digest; None if ``factory`` is not a class (or a configured one).
    """
    factory, kwargs = _unwrapped(factory)
    if not isinstance(factory, type):
        return None
    parts = [f"{factory.__module__}.{factory.__qualname__}", repr(tuple(sorted(kwargs.items())))]
    for name in sorted(n for n in dir(factory) if not n.startswith("_")):
        value = getattr(factory, name)
        if isinstance(value, type) and dataclasses.is_dataclass(value):
            parts.append(f"{name}={value()!r}")  # its defaults, not only its name
        elif dataclasses.is_dataclass(value):
            parts.append(f"{name}={value!r}")
    for cls, signature in _constructors(factory):
        parameters = signature.parameters.values()
        parts.append(f"{cls.__qualname__}({', '.join(f'{p.name}={p.default!r}' for p in parameters)})")
    return hashlib.sha256("\n".join(parts).encode()).hexdigest()


def _summary(cls: type) -> str:
    """The first line of a class docstring, up to its first colon: ``Classical MPC``."""
    return (inspect.getdoc(cls) or cls.__name__).splitlines()[0].partition(":")[0].strip()


def mpc_agent_classes() -> list[type[mpc.MPCAgent]]:
    """The MPC agents of :mod:`fbmpc_gym.agents.mpc` with a formulation, in definition order."""
    return [
        cls for cls in vars(mpc).values()
        if isinstance(cls, type) and issubclass(cls, mpc.MPCAgent) and cls.formulation
        and cls.__module__ == mpc.__name__
    ]


def mpc_spec(cls: type[mpc.MPCAgent]) -> ControllerSpec:
    """The registry entry of an MPC agent class: named and run on its ``formulation`` (the
    agents require that state variant), reading its ``observation_keys``."""
    return ControllerSpec(cls.formulation, cls.formulation, cls, (), _summary(cls),
                          tuple(cls.observation_keys), TUNING_SAMPLE_COSTS.get(cls.formulation),
                          settings_digest=settings_digest(cls))


def _builtin_controllers() -> dict[str, ControllerSpec]:
    specs = {spec.name: spec for spec in map(mpc_spec, mpc_agent_classes())}
    specs["impedance"] = ControllerSpec(
        "impedance", "classical", ImpedanceController, (), "Cartesian impedance baseline",
        tuple(ImpedanceController.observation_keys), TUNING_SAMPLE_COSTS["impedance"],
        settings_digest=settings_digest(ImpedanceController),
    )
    specs["hold"] = ControllerSpec(
        "hold", "classical", JointPDPolicy, (),
        "gravity compensation + joint PD holding q0: never touches the table; a smoke test",
        JointPDPolicy.observation_keys, settings_digest=settings_digest(JointPDPolicy),
    )
    return specs


_CONTROLLERS: dict[str, ControllerSpec] = _builtin_controllers()
MPC_CONTROLLERS: tuple[str, ...] = tuple(cls.formulation for cls in mpc_agent_classes())
"""The registry names of the MPC formulations (``classical``, ``torque``, ``force``)."""
_PREFIXES: dict[str, Callable[[str], ControllerSpec]] = {}


def register_controller(spec: ControllerSpec, *, overwrite: bool = False) -> None:
    """Add ``spec`` to the registry under ``spec.name``.

    :raises ValueError: if the name is taken (and not ``overwrite``) or contains ':'.
    """
    if ":" in spec.name:
        raise ValueError(f"a plain controller name cannot contain ':', got {spec.name!r}")
    if spec.name in _CONTROLLERS and not overwrite:
        raise ValueError(f"controller {spec.name!r} is already registered (pass overwrite=True)")
    _CONTROLLERS[spec.name] = spec


def register_controller_prefix(
    prefix: str, builder: Callable[[str], ControllerSpec], *, overwrite: bool = False
) -> None:
    """Resolve names ``"<prefix>:<argument>"`` with ``builder(argument) -> ControllerSpec``.

    E.g. ``register_controller_prefix("sac", load_sac_spec)`` makes ``--controllers
    sac:models/sac.zip`` work. The builder must be importable in worker processes (register
    it at import time of the module that defines it).

    :raises ValueError: if the prefix is taken (and not ``overwrite``) or is not a word.
    """
    if not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", prefix):
        raise ValueError(f"prefix must be a word like 'sac', got {prefix!r}")
    if prefix in _PREFIXES and not overwrite:
        raise ValueError(f"prefix {prefix!r} is already registered (pass overwrite=True)")
    _PREFIXES[prefix] = builder


def controller_names() -> list[str]:
    """Registered plain names and prefixes (as ``"prefix:..."``)."""
    return list(_CONTROLLERS) + [f"{p}:..." for p in _PREFIXES]


def resolve_controller(name: str) -> ControllerSpec:
    """The :class:`ControllerSpec` of ``name`` (a registered name or ``"prefix:argument"``).

    :raises ValueError: naming the registered controllers if ``name`` is unknown.
    """
    if name in _CONTROLLERS:
        return _CONTROLLERS[name]
    prefix, sep, argument = name.partition(":")
    if sep and prefix in _PREFIXES:
        spec = _PREFIXES[prefix](argument)
        return dataclasses.replace(spec, name=name) if spec.name != name else spec
    raise ValueError(f"controllers: unknown controller {name!r}; registered: {controller_names()}")


def sample_cost_of(name: str) -> SampleCost | None:
    """The sample cost of the controller ``name`` as a study directory names it, for tables
    made again from saved runs: :func:`resolve_controller`'s, else that of the controller
    before the last ``@`` (an experiment's variant ``"force@horizon=1"`` runs its weights);
    None when neither resolves (a custom spec, a trained run no longer at its path or without
    the ``rl`` extra to read it).
    """
    for candidate in dict.fromkeys((name, name.rpartition("@")[0] or name)):
        try:
            return resolve_controller(candidate).sample_cost
        except (ValueError, OSError, MissingExtraError):
            continue
    return None


def _compiles(factory: Any) -> bool:
    """Whether ``factory`` builds an MPC agent (which loads compiled solvers from the cache)."""
    factory, _ = _unwrapped(factory)
    return isinstance(factory, type) and issubclass(factory, mpc.MPCAgent)


def check_compile_cache(specs: Iterable[ControllerSpec]) -> None:
    """Check, before any run starts, that the compile cache is safe to load from when one of
    ``specs`` is an MPC agent (its solvers are compiled C loaded from the cache).

    There is no uncompiled solver to fall back to: without this check every MPC run of a
    study would fail, one by one, with the same error.

    :raises ValueError: naming the cache directory, why it is refused and the fix.
    """
    names = [spec.name for spec in specs if _compiles(spec.factory)]
    if not names:
        return
    from fbmpc_gym._compile import CompilationError, cache_directory  # noqa: PLC0415

    try:
        cache_directory()
    except CompilationError as exc:
        raise ValueError(f"compile cache: the MPC controllers {names} load their compiled "
                         f"solvers from the cache, and {exc}") from None


def make_study_env(spec: ControllerSpec, pid: bool, preset: str, env_id: str = ENV_ID,
                   render_mode: str | None = None, contact: str | None = None) -> Any:
    """The env of one controller in a study: ``gym.make(env_id, state_variant=..., torque_pid=pid,
    preset=preset, render_mode=..., [contact=...,] **spec.env_kwargs)``.

    :param contact: the env's contact model; None = the env's default.
    """
    kwargs: dict[str, Any] = dict(
        state_variant=spec.state_variant, torque_pid=pid, preset=preset, render_mode=render_mode
    )
    if contact is not None:
        kwargs["contact"] = contact
    kwargs.update(dict(spec.env_kwargs))
    return gym.make(env_id, **kwargs)


def _sb3_controller(algo: str, argument: str) -> ControllerSpec:
    """``"<algo>:PATH"``: a trained SB3 run (directory or model.zip, or ``pretrained``)."""
    loader = SB3PolicyLoader.from_argument(algo, argument)
    return ControllerSpec(f"{algo}:{argument}", loader.state_variant, loader, (),
                          f"{algo.upper()} policy from {loader.path}",
                          sample_cost=training_sample_cost(loader.path),
                          model_digest=loader.model_digest())


for _algo in ALGOS:
    register_controller_prefix(_algo, functools.partial(_sb3_controller, _algo))
