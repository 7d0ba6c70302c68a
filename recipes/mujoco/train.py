"""One training run: (environment, setting, method, seed) → learning curve, final score.

Methods (all the same :class:`~recipes.mujoco.policy.PolicyModule`; the names of
:mod:`recipes.common.methods`):

- ``bc``: the (scarce) expert data only;
- ``nbcu``: the union, every weight 1;
- ``iswbc_paper``: the union with :class:`~lightning_iswbc.DiscriminatorCallback` and the paper's
  discriminator, joint schedule, interpolate gradient penalty (the published MuJoCo protocol);
- ``iswbc``: the union with the callback's default estimator, fitted before training (this
  recipe's data mark episode starts, so for its continuous actions the action-noise mixture
  pooled over each episode, ``lightning_iswbc.estimators.EPISODIC_DEFAULT``; ``--estimator`` picks
  another, e.g. ``conditional``);
- ``oracle``: BC on the expert data plus the clean part of the supplementary data;
- ``demodice`` / ``dwbc``: the union with the package's ``DemoDICECallback`` /
  ``DWBCCallback``.

Run one by hand (``--help`` lists every field of :class:`Config`; the run's JSON, its
``config.yaml`` and its logs go to ``--out``, default ``runs/mujoco_train``)::

    python -m recipes.mujoco.train --env Hopper-v5 --setting noisy_expert --method iswbc --steps 20000
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from functools import partial
from pathlib import Path
from typing import Any

import gymnasium as gym
import lightning as L
import numpy as np
import torch
from torch.utils.data import DataLoader, RandomSampler

from lightning_iswbc import ImportanceWeightedSampler, PaperDiscriminator, batch_collate
from recipes.common.grid import run_single
from recipes.common.loggers import finish, make_logger
from recipes.common.methods import check_method, make_weighting, training_set
from recipes.mujoco.data import (
    OfflineData,
    load_hdf5,
    load_mask,
    load_minari,
    load_source,
    make_own,
    make_setting,
    random_policy,
    source_rows,
)
from recipes.mujoco.experts import EXPERT_DIR, ensure_minari, load_expert, rollout_returns
from recipes.mujoco.policy import EvalCallback, PolicyModule

METHODS = ("bc", "nbcu", "iswbc_paper", "iswbc", "oracle", "demodice", "dwbc")
OWN = "own"  # the setting of your own expert and supplementary files


@dataclass
class Config:
    """Everything one run depends on.

    Attributes:
        env: Gymnasium task with box states and actions, e.g. ``Hopper-v5`` (any task with your own
            ``expert``/``supplementary`` files; ours need a committed expert).
        setting: ``noisy_expert``, ``expert_random``, ``full_replay`` or ``expert``, built from our
            experts; ``own`` (your ``expert`` and ``supplementary`` files). Empty: ``own`` when
            those files are given, else ``noisy_expert``.
        method: one of :data:`METHODS`.
        seed: seed of the networks, the data corruption and the batches.
        steps: policy gradient steps.
        batch_size: samples per policy step (and per discriminator step).
        lr: Adam learning rate of the policy (the published 3e-4; see the README's
            calibration notes).
        eval_every: training steps between evaluations.
        eval_episodes: episodes per evaluation (seeded 2021 + i, the same every time).
        final_evals: the final score is the mean of the last this many evaluations.
        subsample: keep every n-th step of the expert trajectory (GAIL protocol). 0: 20 for our
            generated settings (the calibration in the README), 1 (everything) for your own files.
        gp_coef: ``iswbc_paper``'s interpolate gradient penalty coefficient (published code: 1).
        data: ``minari`` (our generated datasets, or public ones by ID with
            ``expert_source``/``random_source``) or a path prefix ``X`` with ``X_expert.hdf5``
            and ``X_random.hdf5`` in D4RL layout.
        expert_source: Minari dataset ID of the expert trajectories (default: ours).
        random_source: Minari dataset ID of the random trajectories (default: ours).
        replay_source: ``full_replay``'s data: a D4RL-style ``.hdf5`` file or a Minari
            dataset ID (default ``runs/mujoco_experts/<env>_replay.hdf5``, written by
            ``python -m recipes.mujoco.experts --algo sac``; with ``data=X``: ``X_replay.hdf5``).
        max_replay: ``full_replay`` keeps the first this many transitions.
        expert_dir: folder of the expert ``.npz`` files (normalised score anchors).
        threads: torch threads of this process.
        expert: your own expert data: a D4RL-style ``.hdf5`` file or a Minari dataset ID (setting
            ``own``; all of it is expert data).
        supplementary: your own supplementary data, the same formats, used as it is.
        corrupted_mask: optional: which supplementary transitions are corrupted, one 0/1 per
            transition in the file's order (``.npy``, or text with one value per line). Gives the
            oracle and the weights' clean-vs-corrupted AUC; the other methods never read it.
        expert_return: the return that scores 100% (normalised score). Default: our expert's
            measured return, or with your own files the mean return of the ``expert`` file's episodes.
        random_return: the return that scores 0%. Default: our measured random return, or with your
            own files the uniform-random policy's, measured over 10 episodes before training.
        resample: ``iswbc``/``iswbc_paper``: apply the weights by drawing each batch ∝ weight
            (``ImportanceWeightedSampler``) instead of weighting each sample's loss.
        estimator: ``iswbc`` only: the ratio estimator with its options, as
            ``make_estimator`` reads them (``conditional@marginal_power=0.5``); empty for the
            callback's default.
        policy: the policy's distribution: ``tanh_gaussian`` (the published code's: a Gaussian on
            ``atanh(a)``) or ``bounded_gaussian`` (a Gaussian on ``a`` with mean ``tanh(m(s))``).
        extra: more keyword arguments for the weighting callback (not on the command line):
            ``postprocess``, ``name``; ``rule=DemoDICE(...)`` / ``rule=DWBC(...)``, or
            ``estimator=PaperDiscriminator(...)`` for ``iswbc_paper``.
    """

    env: str = "Hopper-v5"
    setting: str = ""
    method: str = "iswbc"
    seed: int = 0
    steps: int = 20_000
    batch_size: int = 256
    lr: float = 3e-4
    eval_every: int = 5_000
    eval_episodes: int = 10
    final_evals: int = 3
    subsample: int = 0
    gp_coef: float = 1.0
    data: str = "minari"
    expert_source: str = ""
    random_source: str = ""
    replay_source: str = ""
    max_replay: int = 1_000_000
    expert_dir: str = str(EXPERT_DIR)
    threads: int = 1
    expert: str = ""
    supplementary: str = ""
    corrupted_mask: str = ""
    expert_return: float | None = None
    random_return: float | None = None
    resample: bool = False
    estimator: str = ""
    policy: str = "tanh_gaussian"
    extra: dict[str, Any] = field(default_factory=dict)


def resolve(cfg: Config) -> Config:
    """``cfg`` with its automatic fields filled in (``setting``, ``subsample``), after checking that
    its data arguments go together; every run and grid cell goes through it first.

    Raises:
        ValueError: with what to pass instead.
    """
    own = bool(cfg.expert or cfg.supplementary)
    if own:
        if not (cfg.expert and cfg.supplementary):
            given, missing = ("expert", "supplementary") if cfg.expert else ("supplementary", "expert")
            raise ValueError(f"your own data needs both --expert FILE and --supplementary FILE; got --{given} only "
                             f"(add --{missing})")  # fmt: skip
        if cfg.setting not in ("", OWN):
            raise ValueError(f"--setting {cfg.setting} builds its data from our experts, but --expert/--supplementary "
                             "give your own: leave --setting out (or pass --setting own)")  # fmt: skip
        if cfg.data != "minari" or cfg.expert_source or cfg.random_source or cfg.replay_source:
            raise ValueError("--data, --expert-source, --random-source and --replay-source build our settings; "
                             "with --expert/--supplementary leave them out")  # fmt: skip
    elif cfg.setting == OWN:
        raise ValueError("setting 'own' trains on your files: pass --expert FILE --supplementary FILE")
    elif cfg.corrupted_mask:
        raise ValueError("--corrupted-mask flags transitions of your --supplementary file; pass that file too")
    setting = cfg.setting or (OWN if own else "noisy_expert")
    return replace(cfg, setting=setting, subsample=cfg.subsample or (1 if own else 20))


def _env_spaces(env_id: str) -> tuple[gym.spaces.Box, gym.spaces.Box]:
    try:
        env = gym.make(env_id)
    except gym.error.Error as err:
        raise ValueError(f"cannot make the Gymnasium task {env_id!r} ({err}); pass --env with a registered ID") from err
    obs_space, act_space = env.observation_space, env.action_space
    env.close()
    if not (isinstance(obs_space, gym.spaces.Box) and isinstance(act_space, gym.spaces.Box)):
        raise ValueError(f"{env_id}: this recipe's policy needs box states and actions, the task has "
                         f"{obs_space} and {act_space}")  # fmt: skip
    return obs_space, act_space


def load_own(cfg: Config) -> OfflineData:
    """Setting ``own``: your files, checked against the task before anything trains."""
    obs_space, act_space = _env_spaces(cfg.env)
    expert, supp = load_source(cfg.expert), load_source(cfg.supplementary)
    mask = None
    if cfg.corrupted_mask:
        mask = load_mask(cfg.corrupted_mask, source_rows(cfg.supplementary, supp), cfg.supplementary)
    low, high = act_space.low.astype(np.float64), act_space.high.astype(np.float64)
    unit = bool(np.allclose(low, -1) and np.allclose(high, 1))
    for src, trajs in ((cfg.expert, expert), (cfg.supplementary, supp)):
        obs, act = (np.concatenate([t[k] for t in trajs]) for k in ("obs", "action"))
        if obs.shape[1:] != obs_space.shape or act.shape[1:] != act_space.shape:
            raise ValueError(f"{src}: states {obs.shape[1:]} and actions {act.shape[1:]} per transition, but {cfg.env} has "
                             f"{obs_space.shape} and {act_space.shape}: is --env the task these data came from?")  # fmt: skip
        slack = 1e-3 * (high - low)
        if (act < low - slack).any() or (act > high + slack).any():
            raise ValueError(f"{src}: actions lie outside {cfg.env}'s action box [{low.min():g}, {high.max():g}] "
                             f"(range {act.min():g} .. {act.max():g}); the tanh policy acts only inside it")  # fmt: skip
        if not unit:
            for t in trajs:  # to [-1, 1], where the tanh policy lives; PolicyModule.act maps back
                t["action"] = (2 * (np.clip(t["action"], low, high) - low) / (high - low) - 1).astype(np.float32)
    data = make_own(expert, supp, mask, subsample=cfg.subsample)
    if not unit:
        data.action_low, data.action_high = low, high
    return data


def anchors(cfg: Config, data: OfflineData) -> tuple[float, float]:
    """``(expert_return, random_return)`` of the normalised score (see :class:`Config`), found or
    measured before training, so that a missing anchor stops the run at its start; ``data`` is the
    run's (with your own files it knows the expert file's mean return)."""
    cfg = resolve(cfg)
    expert, rand = cfg.expert_return, cfg.random_return
    if cfg.setting == OWN:
        if expert is None:
            expert = data.expert_source_return
        if rand is None:
            rand = float(rollout_returns(cfg.env, random_policy(cfg.env, 1000), 10, 1000).mean())
    elif expert is None or rand is None:
        ours = load_expert(cfg.env, cfg.expert_dir)
        expert = ours.mean_return if expert is None else expert
        rand = ours.random_return if rand is None else rand
    if not np.isfinite([expert, rand]).all() or expert == rand:
        raise ValueError(f"the normalised score needs two different, finite returns; got expert {expert} and random "
                         f"{rand}: pass --expert-return R --random-return R")  # fmt: skip
    return float(expert), float(rand)


def load_data(cfg: Config) -> OfflineData:
    """The run's tensors, built from Minari datasets or D4RL-style HDF5 files."""
    cfg = resolve(cfg)
    if cfg.setting == OWN:
        return load_own(cfg)
    if cfg.data == "minari":
        eid, rid = cfg.expert_source, cfg.random_source
        if not (eid and rid):
            eid, rid = ensure_minari(cfg.env, expert_dir=cfg.expert_dir)
        expert, rand = load_minari(eid), load_minari(rid)
    else:
        expert, rand = load_hdf5(f"{cfg.data}_expert.hdf5"), load_hdf5(f"{cfg.data}_random.hdf5")
    replay = load_replay(cfg) if cfg.setting == "full_replay" else None
    return make_setting(cfg.setting, expert, rand, subsample=cfg.subsample, seed=cfg.seed, replay_trajs=replay,
                        max_replay=cfg.max_replay)  # fmt: skip


def load_replay(cfg: Config) -> list:
    """``full_replay``'s trajectories from ``cfg.replay_source`` (see :class:`Config`)."""
    src = cfg.replay_source or (
        f"{cfg.data}_replay.hdf5" if cfg.data != "minari" else f"runs/mujoco_experts/{cfg.env}_replay.hdf5"
    )
    if src.endswith((".hdf5", ".h5")) and not Path(src).exists():
        raise FileNotFoundError(
            f"full_replay needs the expert's training data at {src}; write it with "
            f"`python -m recipes.mujoco.experts --env {cfg.env} --algo sac --steps N` (it saves the SAC "
            "replay buffer there), or point Config.replay_source / --replay-source at a D4RL-style file "
            "or a Minari dataset ID"
        )
    return load_source(src)


def build(cfg: Config, data: OfflineData) -> tuple[PolicyModule, DataLoader, list[L.Callback]]:
    """The module, the loader and the weighting callback(s) of ``cfg.method``."""
    check_method(cfg.method, METHODS)
    obs_dim, act_dim = data.expert["obs"].shape[1], data.expert["action"].shape[1]
    module = PolicyModule(obs_dim, act_dim, data.obs_mean, data.obs_std, lr=cfg.lr, action_low=data.action_low,
                          action_high=data.action_high, policy=cfg.policy)  # fmt: skip
    callbacks: list[L.Callback] = []
    weighted: ImportanceWeightedSampler | None = None
    if cfg.resample and cfg.method not in ("iswbc", "iswbc_paper"):
        raise ValueError(f"`resample` applies ISW-BC's weights by resampling; method {cfg.method!r} has none to apply")
    if cfg.method == "oracle" and not bool(data.is_corrupted.any()):
        raise ValueError(f"the oracle needs known corruption to leave out; setting {cfg.setting!r} has none "
                         "(its oracle would be NBCU)")  # fmt: skip
    train_set = training_set(cfg.method, data.expert, data.supplementary, is_corrupted=data.is_corrupted)
    if cfg.resample:  # checked above: an ISW-BC method
        weighted = ImportanceWeightedSampler(torch.ones(len(train_set)), num_samples=cfg.eval_every * cfg.batch_size,
                                             seed=cfg.seed)  # fmt: skip
    # iswbc_paper: the published configuration (joint schedule, interpolate penalty); DemoDICE and
    # DWBC as published (their components' defaults); see recipes/mujoco/README.md.
    paper = PaperDiscriminator(gradient_penalty="interpolates", gp_coef=cfg.gp_coef)
    cb = make_weighting(cfg.method, data.expert, train_set, seed=cfg.seed,
                        iswbc={"estimator": cfg.estimator or "auto", "sampler": weighted, **cfg.extra},
                        iswbc_paper={"estimator": paper, "schedule": "joint", "sampler": weighted, **cfg.extra},
                        demodice=cfg.extra, dwbc=cfg.extra)  # fmt: skip
    if cb is not None:
        callbacks.append(cb)
    # One "epoch" = one evaluation interval: epoch-end work (full-union weight refresh,
    # metrics) then runs once per evaluation instead of every len(union)/batch steps.
    g = torch.Generator().manual_seed(cfg.seed)
    sampler = weighted or RandomSampler(train_set, replacement=True, num_samples=cfg.eval_every * cfg.batch_size, generator=g)
    loader = DataLoader(train_set, batch_size=cfg.batch_size, sampler=sampler, collate_fn=batch_collate)
    return module, loader, callbacks


def run_name(cfg: Config) -> str:
    """``<env>_<setting>_<method>_s<seed>``: the run's result file and its logger's version."""
    cfg = resolve(cfg)
    return f"{cfg.env}_{cfg.setting}_{cfg.method}_s{cfg.seed}"


def run(cfg: Config, progress: bool = False, logger: str = "none", log_dir: str | Path = "",
        data: OfflineData | None = None) -> dict[str, Any]:  # fmt: skip
    """Train and evaluate one configuration; returns the result row plus curves and weights.

    ``logger`` (``csv``, ``tensorboard``, ``wandb``, ``none``) receives the callbacks' metrics, the
    policy's ``train/nll``, every ``eval/return`` and, at the end, the final scores and the weight
    histogram, under ``log_dir/mujoco/<run_name>``. ``data``: train on these tensors instead of
    the ones ``cfg``'s data fields name (the robustness suite's own corruptions); the normalised
    score's anchors are still ``cfg``'s (by default our expert's and the random policy's returns)."""
    torch.set_num_threads(cfg.threads)
    if data is not None and (cfg.setting or cfg.subsample or cfg.expert or cfg.supplementary or cfg.corrupted_mask
                             or cfg.data != "minari" or cfg.expert_source or cfg.random_source or cfg.replay_source):
        raise ValueError("`data` given: the data fields of `cfg` (setting, subsample, expert, supplementary, "
                         "corrupted_mask, data, *_source) would be ignored; leave them at their defaults")  # fmt: skip
    cfg = resolve(cfg)
    L.seed_everything(cfg.seed, workers=True, verbose=False)
    if data is None:
        data = load_data(cfg)
    expert_return, random_return = anchors(cfg, data)  # before training: a missing anchor costs nothing
    module, loader, callbacks = build(cfg, data)
    evaluator = EvalCallback(cfg.env, cfg.eval_every, cfg.eval_episodes)
    log = make_logger(logger, log_dir, name="mujoco", version=run_name(cfg))
    trainer = L.Trainer(
        max_steps=cfg.steps,
        callbacks=[*callbacks, evaluator],
        logger=log,
        enable_checkpointing=False,
        enable_progress_bar=progress,
        enable_model_summary=False,
        accelerator="cpu",
        devices=1,
        num_sanity_val_steps=0,
    )
    t0 = time.perf_counter()
    trainer.fit(module, loader)
    wall = time.perf_counter() - t0
    eval_time = getattr(evaluator, "eval_seconds", 0.0)
    final = float(np.mean([r for _, r, _ in evaluator.history[-cfg.final_evals :]]))
    last_stats = evaluator.stats[-cfg.final_evals :]
    norm = (final - random_return) / (expert_return - random_return)
    out: dict[str, Any] = {
        "env": cfg.env,
        "setting": cfg.setting,
        "method": cfg.method,
        "seed": cfg.seed,
        "steps": cfg.steps,
        "return": final,
        "normalized_score": norm,
        "expert_return": expert_return,
        "random_return": random_return,
        "wall_s": wall,
        "train_steps_per_s": cfg.steps / max(wall - eval_time, 1e-9),
        "n_expert": len(data.expert["obs"]),
        "n_supplementary": len(data.supplementary["obs"]),
        # What the final policies play: mean |a|² per step and episode length over the last evaluations.
        "eval_action_sq": float(np.mean([s["action_sq"] for s in last_stats])),
        "eval_length": float(np.mean([s["length"] for s in last_stats])),
        "curve": [(s, r) for s, r, _ in evaluator.history],
    }
    weighting = [c for c in callbacks if hasattr(c, "weights")]
    if weighting and weighting[0].weights is not None:
        cb = weighting[0]
        w = cb.weights
        u = loader.dataset
        out["weights"] = {
            "expert": w[u.is_expert].tolist(),
            "clean": w[~u.is_expert & ~u.is_corrupted].tolist(),
            "corrupted": w[u.is_corrupted].tolist(),
        }
        out.update({k.replace("/", "_"): v for k, v in cb.weight_metrics().items()})
    finish(log, {"final/return": final, "final/normalized_score": norm}, step=trainer.global_step,
           weights=weighting[0].weights if weighting else None)  # fmt: skip
    return out


def main(argv: list[str] | None = None) -> dict[str, Any]:
    return run_single(__doc__, Config, partial(run, progress=True), run_name, argv, out="runs/mujoco_train")


if __name__ == "__main__":
    main()
