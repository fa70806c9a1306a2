"""Training hyperparameters, kept apart from the env: the paper's and the default tuned here.

Each :class:`TrainConfig` field declares its type and range (the counts capped as ``pivotctl train``'s,
:mod:`pivotctl.caps`) and, where it names something fixed, its choices: wherever a setting is read from a
file (a tune file's ``[train]`` and ``[search]``, a run file's ``config`` on ``train --resume``) it is checked
against them by :func:`pivotctl.tables.validated`, so that a run file cannot hold what a tune file may not.
Part and backend names depend on the scene and the installed backends, and are checked where those are known.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Annotated, Literal

from annotated_types import Interval, Len, MinLen

from pivotctl import caps
from pivotctl.tables import TABLE
from pivotctl.tunings import TUNINGS

Steps = Annotated[int, Interval(ge=1, le=caps.TRAIN_STEPS_MAX)]
"""A count of env steps."""
Epochs = Annotated[int, Interval(ge=1, le=caps.EPOCHS_MAX)]
Fraction = Annotated[float, Interval(ge=0, le=1)]
Coefficient = Annotated[float, Interval(ge=0, le=10)]
LogStd = Annotated[float, Interval(ge=-20, le=2)]
Width = Annotated[int, Interval(ge=1, le=caps.NETWORK_WIDTH_MAX)]
Names = Annotated[tuple[str, ...], MinLen(1)]
"""Parts or backends, at least one."""
TuningName = Literal[tuple(TUNINGS)]
"""A scripted teacher's tuning, by name."""


@dataclass(frozen=True)
class TrainConfig:
    """Everything PPO needs beyond the env. Steps count env steps summed over all envs."""

    __pydantic_config__ = TABLE

    n_envs: Annotated[int, Interval(ge=1, le=caps.ENVS_MAX)] = 32
    """Parallel envs, stepped in-process (DummyVecEnv): on two cores that is 1.8-2.4x faster than
    subprocesses (benchmarks/vec_env_speed.py)."""
    rollout_steps: Steps = 4096
    """Env steps per PPO rollout, across all envs (each env runs ``rollout_steps / n_envs``)."""
    batch_size: Steps = 1024
    """Minibatch size of the PPO update."""
    n_epochs: Epochs = 10
    """Passes over each rollout."""
    learning_rate: Fraction = 1e-4
    lr_schedule: Literal["constant", "linear"] = "linear"
    """``constant``, or ``linear`` decay to zero at ``total_steps``: early PPO policies here pivot
    well and later updates drift, so annealing keeps what was learned."""
    gamma: Fraction = 0.99
    gae_lambda: Fraction = 0.95
    clip_range: Coefficient = 0.2
    ent_coef: Coefficient = 0.0
    vf_coef: Coefficient = 0.5
    max_grad_norm: Annotated[float, Interval(ge=0, le=1e3)] = 0.5
    target_kl: Coefficient | None = 0.02
    """Stop an update early once the KL divergence passes this (SpinningUp's habit)."""
    net_arch: Annotated[tuple[Width, ...], Len(1, caps.NETWORK_LAYERS_MAX)] = (64, 64)
    """Hidden layers of both the policy and the value network."""
    log_std_init: tuple[LogStd, LogStd] = (-0.5, -1.0)
    """Initial log standard deviation of the Gaussian policy per action (arm, grip): the arm explores
    widely (0.61 of its range), the grip less (0.37), since a grip loosened too far drops the part."""
    demos: Annotated[int, Interval(ge=0, le=caps.DEMOS_MAX)] = 0
    """Scripted episodes (at random targets) the policy imitates before PPO starts (behaviour
    cloning, :mod:`pivotctl.demos`); 0 starts from a random policy."""
    demo_epochs: Epochs = 100
    """Passes over the demonstrations when cloning them before PPO starts."""
    demo_noise: tuple[Fraction, Fraction] = (0.1, 0.03)
    """Standard deviation of the noise on the executed demonstration actions (arm, grip)."""
    demo_tuning: TuningName | None = None
    """The scripted teacher's tuning by name (:data:`pivotctl.tunings.TUNINGS`); None: the one for the
    env's setpoint stream (``smoothed`` through ruckig, ``jumping`` otherwise)."""
    demo_successes_only: bool = False
    """Clone only the demonstrations in which the teacher succeeds."""
    demo_command_noise: tuple[Fraction, Fraction] = (0.0, 0.0)
    """Standard deviation of the noise on the observed action last sent (arm, grip) when cloning, with the
    labels left clean (:func:`pivotctl.demos.command_noise`); only the ``command`` and ``integral``
    observations have that input."""
    demo_grip_expectile: Annotated[float, Interval(ge=0.01, le=0.99)] = 0.5
    """Expectile of the grip in the cloning loss, in (0, 1): above 0.5 a grip looser than the teacher's
    costs more than one as much tighter (:class:`pivotctl.demos.Imitation`); 0.5: mean squared error."""
    demo_anchor: Annotated[int, Interval(ge=0, le=caps.EPOCHS_MAX)] = 0
    """Imitation minibatch steps on the demonstrations after each PPO update (0: none): they keep PPO from
    unlearning the cloned policy, which a lower learning rate alone does not."""
    normalize_reward: bool = True
    """Scale rewards by a running estimate of the return's spread (VecNormalize)."""
    total_steps: Steps = 600_000
    """Env steps in all. With the linear learning-rate decay this also sets how fast the rate falls, so a
    longer run is not simply more of a shorter one."""
    eval_every: Steps = 100_000
    """Env steps between periodic evaluations."""
    eval_runs: Annotated[int, Interval(ge=1, le=caps.RUNS_PER_CELL_MAX)] = 2
    """Episodes per target in the periodic evaluation."""
    eval_parts: Names | None = None
    """Catalog parts of the periodic evaluation; None: the run's own part."""
    train_backends: Names | None = None
    """Backends the training envs take in turn (env i runs on ``train_backends[i % len]``), so that
    the policy meets each simulator's contact model, and so do the demonstrations (episode i on
    ``train_backends[i % len]``) and the periodic evaluation (on each); None: the env spec's backend
    alone."""
    checkpoint_every: Steps = 200_000
    """Env steps between checkpoints."""

    @property
    def n_steps(self) -> int:
        """Env steps per env per rollout."""
        return max(1, self.rollout_steps // self.n_envs)


PRESETS: dict[str, TrainConfig] = {
    "paper": TrainConfig(
        n_envs=8, rollout_steps=8000, batch_size=1000, n_epochs=10, learning_rate=3e-4, gamma=0.99,
        gae_lambda=0.97, target_kl=0.015, lr_schedule="constant", net_arch=(32, 24, 10), log_std_init=(-0.5, -0.5),
        normalize_reward=False, total_steps=4_000_000,
        eval_every=200_000, checkpoint_every=400_000,
    ),
    "default": TrainConfig(demos=180, log_std_init=(-3.0, -4.5)),
    "scratch": TrainConfig(),
    "smoothed": TrainConfig(demos=180, log_std_init=(-1.5, -3.0)),
    "randomized": TrainConfig(demos=600, demo_anchor=20, log_std_init=(-3.0, -4.5), total_steps=300_000,
                              eval_every=50_000, eval_runs=4, eval_parts=("1", "2", "3")),
    "deploy": TrainConfig(demos=4000, demo_epochs=200, demo_noise=(0.1, 0.01), demo_anchor=20, demo_tuning="tilted",
                          demo_successes_only=True, demo_command_noise=(0.0, 0.2), demo_grip_expectile=0.75,
                          log_std_init=(-3.0, -4.5),
                          total_steps=50_000, eval_every=25_000, eval_runs=4, eval_parts=("1", "2", "3")),
    "smoke": TrainConfig(
        n_envs=2, rollout_steps=512, batch_size=256, n_epochs=2, total_steps=2048, eval_every=1024, eval_runs=1,
        checkpoint_every=1024,
    ),
}
"""``paper``: the paper's MLP 32-24-10, gamma 0.99, 8000 steps per rollout, 500 rollouts = 4M steps
(SpinningUp's lambda 0.97 and early stop on KL). ``default``: tuned for wall time on two cores, and
to keep what it learns: the policy first imitates 180 noisy scripted episodes, then PPO refines it with
little exploration, so that the stochastic policy PPO improves pivots as the evaluated mean does and
the evaluation does not drift away from its best. It needs the scripted teacher, so the position
actuator. ``scratch``: the same PPO from a random policy, with the exploration that a search from
scratch needs; so wide a noise drops the part in nearly every training episode, and the evaluation
peaks early and then drifts. It is the preset for ``--actuator torque``, which has no scripted teacher.
``smoothed``: for ``--smoothing ruckig``, where the arm cannot flick the part round: the policy
first imitates 180 noisy scripted episodes, then PPO refines it with little exploration (the grip's
window between turning and dropping is narrow). ``randomized``: for a scene with ``[randomize]``
and ``--observation part``: the policy imitates 600 noisy scripted episodes in randomized cells, then
PPO explores little (with more, the part drops in nearly every training episode) and imitation steps
between its updates hold it near the demonstrations; evaluated on parts 1-3. ``deploy``: for
``--observation integral --smoothing ruckig --backend mujoco,pybullet``, the policy trained as it is
deployed: it distils the :data:`~pivotctl.tunings.TILTED` teacher, which knows the part each
randomized cell holds but believes the nominal friction, as the policy must, and grips and tilts so as
to hold parts below it. It clones the 4000 demonstrations (half on each simulator) that the teacher
succeeds in, in 200 epochs: the teacher's failures are timeouts at the joint limit, long episodes that
would weigh on the data out of proportion. Then PPO fine-tunes it for 50 000 steps with imitation steps
between updates; longer PPO loosened the grip on the lightest part. Two changes to the cloning make it
hold across seeds: noise on the observed grip last sent, since a clone that copies it feeds its own
error back (:func:`~pivotctl.demos.command_noise`), and the grip's error as an expectile, since a grip a
little too loose drops the part and one a little too firm only slows it. The grip's demonstration noise
is small because the lightest part's window between sticking and dropping is a few hundredths of the
grip. The docs' research log ("A deployable learned policy: the way there") has the measurements
behind each choice. ``smoke``: a few thousand steps with tiny rollouts, to check the whole pipeline in
seconds."""

EVAL_TARGETS: tuple[float, ...] = (-40.0, -30.0, -20.0, -10.0, 0.0, 10.0, 20.0, 30.0, 40.0)
"""The fixed target set of the periodic evaluation, deg."""


def preset(name: str, **overrides) -> TrainConfig:
    """The preset ``name`` with the given fields replaced; KeyError names an unknown preset."""
    if name not in PRESETS:
        raise KeyError(f"unknown preset {name!r}; choose from {', '.join(PRESETS)}")
    return dataclasses.replace(PRESETS[name], **{k: v for k, v in overrides.items() if v is not None})


def too_many_intervals(config: TrainConfig) -> tuple[str, int] | None:
    """The first of ``eval_every`` and ``checkpoint_every`` that makes more than :data:`caps.INTERVALS_MAX`
    evaluations or checkpoints in ``config``'s run, and its value; None if neither does."""
    for name, every in (("eval_every", config.eval_every), ("checkpoint_every", config.checkpoint_every)):
        if config.total_steps / every > caps.INTERVALS_MAX:
            return name, every
    return None
