"""Caps on the values pivotctl takes from its users, and the ranges a cell's numbers must lie in.

The numbers that enter from a command line, a scene or robot TOML file, or the scene and robot
limits recorded in a run file are checked against these before any work starts, so that a slip such
as ``--runs 1000000000`` or ``physics_dt = 1e-300`` is refused in one line (exit code 2) instead of
hanging or filling memory.

=======================================  ==============================  ==================
value                                    cap                             checked in
=======================================  ==============================  ==================
--seed (every command)                   0 to 2**32 - 1                  cli
train --seeds                            100 seeds                       commands.train
eval --runs, train --eval-runs           10 000 runs per cell            cli
targets in one sweep (eval --targets)    1 000                           sweep.parse_targets
cells in one sweep                       10 000 (backends x parts x      sweep.cells
                                         targets)
eval --workers                           the machine's cores             cli
train --envs                             256                             cli
train --steps, --eval-every,             100 000 000 env steps           cli
--checkpoint-every
evaluations, checkpoints per run         1 000                           cli
deploy --latency                         1 000 driver cycles             cli
deploy --sensor-delay                    63 driver cycles                cli (robots.mock)
deploy --watchdog                        1 000 driver cycles             cli
deploy --joint-noise, --sensor-noise     45 deg                          cli
deploy --duration, one episode           600 s                           cli, scene
[task] max_steps, hold_steps             100 000 control steps           scene
control_dt / physics_dt                  100 physics steps               scene
[sim] physics_dt                         1e-5 to 0.01 s                  scene
[sim] control_dt                         at most 0.1 s                   scene
[sim] settle_time                        at most 1 s                     scene
[sim] noslip_iterations                  at most 1 000                   scene
[sim] gravity                            -100 to 0 m/s^2                 scene
[arm] joint_limit_deg                    at most 180 deg                 scene
masses (arm, fingers, parts)             0.001 to 100 kg                 scene
sizes and distances                      0.0001 to 2 m                   scene
gains (kp), torque_gear                  at most 1e7                     scene
damping                                  at most 1e6                     scene
sliding friction                         at most 10                      scene
[randomize] factors                      0.1 to 10                       scene
[randomize] latency_max                  100 control steps               scene
[randomize] observation_noise            45 deg                          scene
robot period                             0.001 to 0.1 s                  robots.limits
robot max_velocity                       1e-4 to 1e3 per s               robots.limits
robot max_acceleration                   1e-3 to 1e5 per s^2             robots.limits
robot max_jerk                           1e-2 to 1e7 per s^3             robots.limits
robot position limits                    +-2 pi rad (R), +-2 m (finger)  robots.limits
scene and robot TOML files               1 MiB, regular files only       tables.read_toml
run.json                                 1 MiB, regular files only       runs.read_run_file
episodes.csv                             64 MiB                          runs (files.csv_rows)
evaluations.csv, eval_summary.json       1 MiB each                      runs, export
vecnormalize.json                        64 KiB                          runs.read_normalization
eval results.json                        16 MiB                          commands.plot
tune experiment.json, its summary        4 MiB                           tune
policy .zip, policy.onnx                 64 MiB, members 64 MiB          sb3zip, policy
a policy zip's data member               1 MiB                           sb3zip.read_data
a policy zip's members                   64                              sb3zip
policy.json                              4 MiB                           policy.load_exported
ONNX graph                               10 000 nodes, subgraphs too     policy.check_onnx
ONNX tensor (declared or inferred)       16 M elements                   policy.check_onnx
onnxruntime's memory                     512 MiB                         policy.load_exported
robot file [egm], [gripper],             ports 1-65535, times and ids    robots.connections
[part_sensor]                            as stated there
tune: trials in one experiment           1 000                           tune
tune: n_epochs, demo_epochs, demo_anchor 1 000                           tune
tune: demos                              100 000 episodes                tune
tune: ASHA's reduction_factor            16                              tune
emulate egm --runs                       10 000 runs                     cli
emulate egm --max-time                   1 day                           cli
=======================================  ==============================  ==================
"""

from __future__ import annotations

import math
import os

SEED_MAX = 2**32 - 1
"""Largest seed: numpy's legacy seeding, which stable-baselines3 applies to the training seed, takes
0 to 2**32 - 1, and every command takes the same range so that a seed means the same everywhere."""

RUNS_PER_CELL_MAX = 10_000
"""Seeded runs per target x part x backend: 10 000 runs put a success rate's standard error below
0.5 percentage points; more add hours of work, not information."""

TARGETS_MAX = 1_000
"""Targets in one sweep: a 0.1 deg grid across the whole +-40 deg range is 801."""

CELLS_MAX = 10_000
"""Cells (backends x parts x targets) in one sweep: each is a job, a results row and a plot point."""


def workers_max() -> int:
    """Most worker processes for a sweep: one per core. More only add memory (each holds its own
    simulator and torch) and time slicing; the results do not depend on the count."""
    return os.cpu_count() or 1


SEEDS_MAX = 100
"""Seeds of one ``train --seeds``: a run folder each, minutes to hours apiece; a recipe's spread over
seeds is clear from 3-10 of them."""

ENVS_MAX = 256
"""Training envs stepped in one process (the presets use 2 to 32): each holds a simulator of its
own, and the rollout buffer grows with their number."""

TRAIN_STEPS_MAX = 100_000_000
"""Env steps of one training run, and the longest evaluation or checkpoint interval: 25 times the
paper's 4 million, days of training on the two cores these were tuned on."""

INTERVALS_MAX = 1_000
"""Periodic evaluations, and checkpoints, in one training run (``--steps`` over ``--eval-every`` or
``--checkpoint-every``): each writes files and the evaluations take minutes; the presets make 3-20."""

LATENCY_CYCLES_MAX = 1_000
"""Mock robot latency, driver cycles (2 s at 500 Hz): the mock holds one setpoint per cycle of it,
and a robot whose setpoints take effect seconds late cannot pivot."""

WATCHDOG_CYCLES_MAX = 1_000
"""Mock controller watchdog, driver cycles (2 s at 500 Hz, the deploy loop's brake time): a
watchdog that waits longer no longer protects anything."""

NOISE_DEG_MAX = 45.0
"""Standard deviation of a measured angle, deg: beyond the whole +-40 deg workspace a reading says
nothing. Applies to the mock's joint and part-sensor noise and to the randomized observation noise."""

DURATION_MAX_S = 600.0
"""Longest deploy run and longest episode (max_steps x control_dt), s: a pivot takes seconds and the
default episode 40 s. The deploy loop keeps every streamed setpoint (300 000 at 500 Hz)."""

EPISODE_STEPS_MAX = 100_000
"""Control steps per episode (``[task] max_steps``, and so ``hold_steps``): 25 times the paper's 4000."""

SUBSTEPS_MAX = 100
"""Physics steps per control step (control_dt / physics_dt; the default is 5): with the step cap
this bounds an episode to 10 million physics steps."""

PHYSICS_DT_S = (1e-5, 0.01)
"""Physics step, s: above 10 ms the stiff finger servo (about 350 rad/s) goes unstable, below
10 us a second of the cell takes 100 000 steps."""

CONTROL_DT_MAX_S = 0.1
"""Decision period, s (10 Hz): slower, the policy cannot catch a turning part."""

SETTLE_TIME_MAX_S = 1.0
"""Settling at reset, s: the grip builds in the default 0.1 s."""

SOLVER_ITERATIONS_MAX = 1_000
"""MuJoCo noslip iterations per physics step (default 20): each costs as much as a contact solve."""

GRAVITY_MAX = 100.0
"""Magnitude of gravity, m/s^2 (about 10 g)."""

MASS_KG = (1e-3, 100.0)
"""Masses of the arm box, the fingers and the parts, kg: MuJoCo refuses bodies whose mass or inertia
is near zero, and a gripper that carries 100 kg does not pivot parts in its fingertips."""

LENGTH_M = (1e-4, 2.0)
"""Sizes and distances, m: from 0.1 mm (a finger's clearance) to 2 m (a part longer than the arm)."""

GAIN_MAX = 1e7
"""Servo gains (N m/rad, N/m) and the torque gear ratio: 160 times the gripper's 60 000 N/m."""

DAMPING_MAX = 1e6
"""Joint damping, N s/m or N m s/rad: over 3000 times the fingers' 300."""

FRICTION_MAX = 10.0
"""Sliding friction coefficient: real contacts lie below 2."""

FACTOR = (0.1, 10.0)
"""Domain-randomization factors on a nominal value: outside a tenth to ten times it is another cell."""

LATENCY_STEPS_MAX = 100
"""``[randomize] latency_max``, control steps (1 s at 10 ms): the env delays actions by a queue this long."""

DRIVER_PERIOD_S = (1e-3, 0.1)
"""The robot driver's cycle, s: 1 kHz is the fastest common streaming interface, 10 Hz the slowest
that can follow a pivot; with the deploy duration cap this bounds a run to 600 000 cycles."""

VELOCITY = (1e-4, 1e3)
"""A joint's maximum velocity, rad/s or m/s."""

ACCELERATION = (1e-3, 1e5)
"""A joint's maximum acceleration, rad/s^2 or m/s^2."""

JERK = (1e-2, 1e7)
"""A joint's maximum jerk, rad/s^3 or m/s^3; the defaults are 2000 (wrist) and 200 (finger)."""

JOINT_POSITION_MAX = {"R": math.tau, "finger": LENGTH_M[1]}
"""Largest position limit magnitude per joint: a wrist turns at most a turn either way (rad), the
finger's stroke is a size (m)."""

TOML_BYTES_MAX = 2**20
"""Largest scene or robot limits file read, bytes: the examples are under 1 kB."""

INIT_NOISE_MAX_DEG = 10.0
"""Largest start perturbation a run file may record, deg (the env's default is 0.5)."""

POLICY_FILE_BYTES_MAX = 64 * 2**20
"""Largest policy zip or ``policy.onnx`` read, and largest member unpacked from a zip (a cap against
zip bombs), bytes: the example policies are 30-200 kB."""

POLICY_ZIP_MEMBERS_MAX = 64
"""Most members a policy zip may list (stable-baselines3 writes five): :mod:`zipfile` reads the whole
central directory when it opens a zip, and a 44 MB zip of 500 000 empty members took 10 s and 170 MB."""

POLICY_CONTRACT_BYTES_MAX = 4 * 2**20
"""Largest exported ``policy.json`` read, bytes (the examples' are under 10 kB)."""

JSON_COST = 25
"""Python's memory for parsed JSON, per byte of the text, at worst (a file of ``[],`` or ``{},``:
a list or dict object per 3 bytes): what a JSON cap below bounds, times this."""

RUN_FILE_BYTES_MAX = 2**20
"""Largest ``run.json`` read, bytes: the examples' are 3-5 kB (a scene, robot limits, a config and
the command lines); 1 MiB parses into at most :data:`JSON_COST` MiB."""

EPISODE_LOG_BYTES_MAX = 64 * 2**20
"""Largest ``episodes.csv`` read, bytes: a row is about 60 bytes, so a million episodes, which is
:data:`TRAIN_STEPS_MAX` in episodes of 100 steps (the paper's last 4000)."""

EVALUATION_LOG_BYTES_MAX = 2**20
"""Largest ``evaluations.csv``, and largest ``eval_summary.json``, read, bytes: an evaluation's row
is about 100 bytes and a run makes at most :data:`INTERVALS_MAX`; a summary is 2 kB per 9 targets."""

RESULTS_BYTES_MAX = 16 * 2**20
"""Largest eval ``results.json`` read (``pivotctl plot``), bytes: :data:`CELLS_MAX` cells of some 400 bytes."""

EXPERIMENT_BYTES_MAX = 4 * 2**20
"""Largest tune experiment record (``experiment.json``: the tune file as JSON) and experiment summary
read, bytes: a tune file is at most 1 MiB, a summary holds :data:`TRIALS_MAX` trials of under 1 kB."""

NORMALIZATION_BYTES_MAX = 64 * 2**10
"""Largest reward-normalization statistics file (``vecnormalize.json``) read, bytes: six numbers, 200 bytes."""

POLICY_DATA_BYTES_MAX = 2**20
"""Largest ``data`` member of a policy zip read, bytes: stable-baselines3 writes 19-23 kB (the
hyperparameters, and spaces and schedules as base64 pickles, which are skipped unread). The member
is parsed as JSON, so its structure costs at most :data:`JSON_COST` MiB; the 64 MiB of the general
member cap would cost 1.6 GB."""

ONNX_NODES_MAX = 10_000
"""Nodes of an exported ONNX graph, those of its subgraphs (If, Loop, Scan) and functions counted:
pivotctl's export of an MLP of :data:`NETWORK_LAYERS_MAX` layers has under 50; onnxruntime takes
seconds and gigabytes to load a graph of hundreds of thousands."""

ONNX_TENSOR_ELEMENTS_MAX = 2**24
"""Elements of any one tensor of an ONNX model whose size is known before it runs (declared, or
inferred by ONNX shape inference; a free dimension such as the batch counts as 1): 16 M, 64 MiB of
float32, the most a model within the 64 MiB file cap can hold as weights."""

ONNX_MEMORY_BYTES_MAX = 512 * 2**20
"""Memory onnxruntime may hold for a process's exported policies (the arena all their sessions
allocate from; an allocation past it fails the inference): a model's weights (at most the 64 MiB of
the file) and the activations of a batch of 10 000 observations through layers of up to
:data:`NETWORK_WIDTH_MAX` units (160 MB each)."""

NETWORK_LAYERS_MAX, NETWORK_WIDTH_MAX = 8, 4096
"""A recorded network: hidden layers, units per layer (the presets use 2-3 layers of 10-64)."""


EMULATE_MAX_S = 86_400.0
"""Longest ``pivotctl emulate egm --max-time``: a day of rehearsal; without it, the emulator runs until Ctrl-C."""

TRIALS_MAX = 1_000
"""Trials in one tune experiment (the product of the search lists): each is a training run and a folder;
a grid past this is a slip (a list pasted twice), or a search that wants a smarter algorithm than a grid."""

EPOCHS_MAX = 1_000
"""A tune file's ``n_epochs`` and ``demo_epochs`` (passes over a rollout, over the demonstrations), and
``demo_anchor`` (imitation steps per update): the presets use 2-100."""

DEMOS_MAX = 100_000
"""A tune file's scripted demonstration episodes (``demos``): the presets use 180-2000, and each costs an episode."""

REDUCTION_FACTOR_MAX = 16
"""ASHA's reduction factor in a tune file: a milestone keeps the best 1/factor of the trials; the usual is 2-4."""
