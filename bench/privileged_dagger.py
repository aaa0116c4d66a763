"""How far the learning recipe gets when seeing is solved: the privileged MLP, behaviour cloning plus DAgger rounds.

    .venv/bin/python bench/privileged_dagger.py --contract-from CHECKPOINT --out runs/privileged-dagger \
        [--bc-worlds 96 --val-worlds 10 --dagger-worlds 60 --rounds 2 --epochs 30 --ticks 80]

then drive each stage: ``vanp-eval drive --model runs/privileged-dagger/<stage>/privileged-mlp.safetensors``
(stages ``bc``, ``dagger1`` ..). Everything runs in memory on the built-in world *without rendering*, so it takes
minutes where the image recipe's DAgger data takes most of a build.

Per tick of every run the script records what :class:`~training.evaluation.drive.drivers.PrivilegedDriver` gets
(:func:`~training.evaluation.drive.harness.privileged_view`: true (v, ω), 16 rays, 3 pedestrians) and the
expert's command in that state (``Expert.act``, its privileged view). A window at tick t is
:func:`~training.evaluation.privileged.slot_inputs` (the ``planner`` goal L metres along the static-map route, L
drawn once per tick from [3, 8] m as training draws it; the velocities of ticks t-5 .. t) -> the expert's labels
at t .. t+19, normalized with the contract's action limits (``--contract-from``: any policy or privileged
checkpoint of the built-in world, e.g. ``artifacts/default.work/runs/policy/checkpoints/policy.safetensors``).
Behaviour cloning: ``--bc-worlds`` expert runs (seed 7). Round r: ``--dagger-worlds`` runs (seed 7 + 10 r) driven
by the previous MLP mixed with the expert at β = 0.5^r (its goal 4 m along the route, the drive harness's), every
visited state labelled by the expert, aggregated, and the MLP retrained from scratch. Validation: ``--val-worlds``
expert runs (seed 6), the epoch with the lowest normalized MSE kept (``--select last``: the last epoch). The
held-out drive seeds (9, 10, 11) are never used. It differs from ``vanp-eval privileged`` in that nothing is
curated and L is drawn once per tick, not per epoch; it is a measurement of the recipe, not a model to ship.
``--inputs goal,rays,pedestrians`` (say) trains every stage on those groups only, to ask which of them recovery needs.
"""

from __future__ import annotations

import argparse
import copy
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

TAU_P, HORIZON, HIDDEN = 6, 20, 256
BC_SEED, VAL_SEED = 7, 6


def run_world(seed: int, ticks: int, spec, policy=None, beta: float = 1.0,  # noqa: ANN001
              margins: dict[str, float] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """One world driven by the expert (``policy`` None) or the policy/expert mixture -> (windows, targets);
    ``margins``: the expert's ``static_margin`` / ``ped_margin`` (None: its defaults)."""
    import torch

    from export.contract import denormalize_actions, normalize_actions
    from training.evaluation.drive.harness import privileged_view
    from training.evaluation.privileged import slot_inputs
    from training.world.env import World
    from training.world.expert import Expert
    from training.world.local_goal import polar_plan_goal

    world = World()
    world.reset(seed)
    expert = Expert.for_world(world, **(margins or {}))
    coin = np.random.default_rng(np.random.SeedSequence([seed, 0xDA66E2]))  # the mixture's coin, as dagger_run's
    draws = np.random.default_rng(np.random.SeedSequence([seed, 0x60A1]))  # training's L per tick
    vel, rays, peds, labels, goals = [], [], [], [], []
    for k in range(ticks):
        view = privileged_view(world)
        label = expert.act()  # the expert's command in this very state
        goals.append(polar_plan_goal(world, world.gt_pose, expert.goal, float(draws.uniform(3.0, 8.0))))
        vel.append(view.vel)
        rays.append(view.rays)
        peds.append(view.peds)
        labels.append(label)
        cmd = label
        if policy is not None and k >= TAU_P - 1 and coin.random() >= beta:
            x = slot_inputs(polar_plan_goal(world, world.gt_pose, expert.goal, 4.0), np.stack(vel[-TAU_P:]), view.rays, view.peds)
            with torch.no_grad():
                a = denormalize_actions(policy(torch.from_numpy(x))[0].numpy(), spec)  # (τF, 2)
            cmd = (float(a[0, 0]), float(a[0, 1]))
        world.step(*cmd)
    lab = normalize_actions(np.asarray(labels, np.float32), spec)  # (T, 2)
    xs, ys = [], []
    for t in range(TAU_P - 1, ticks - HORIZON + 1):  # the last window ends on the last tick
        xs.append(slot_inputs(goals[t], np.stack(vel[t - TAU_P + 1 : t + 1]), rays[t], peds[t])[0])
        ys.append(lab[t : t + HORIZON])
    return np.stack(xs), np.stack(ys).astype(np.float32)  # (N, F), (N, τF, 2)


def train(x: np.ndarray, y: np.ndarray, xv: np.ndarray, yv: np.ndarray, epochs: int, seed: int = 0,  # noqa: ANN201
          select: str = "val", inputs: tuple[str, ...] | None = None):
    """A fresh PrivilegedMLP on the ``inputs`` groups of (x, y) (None: all), AdamW, batch 64 -> (model, info): the
    epoch with the lowest validation MSE (``select="val"``), or the last one (``"last"``)."""
    import torch
    from torch import nn

    from training.evaluation.privileged import PrivilegedMLP, group_columns, input_stats

    torch.manual_seed(seed)
    # The model picks its columns: the driver still hands it every group.
    cols = group_columns(inputs, TAU_P) if inputs else np.arange(x.shape[1])
    mean, std = input_stats(x[:, cols])
    model = PrivilegedMLP(cols, HIDDEN, HORIZON, mean, std)
    opt = torch.optim.AdamW(model.parameters(), 3e-4, weight_decay=0.01)
    xt, yt, xvt, yvt = (torch.from_numpy(a) for a in (x, y, xv, yv))
    order = np.random.default_rng(seed)
    best: tuple[float, dict, int] = (float("inf"), {}, -1)
    for epoch in range(epochs):
        model.train()
        perm = order.permutation(len(x))
        for i in range(0, len(x) - 63, 64):
            b = torch.from_numpy(perm[i : i + 64])
            loss = nn.functional.mse_loss(model(xt[b]), yt[b])
            opt.zero_grad()
            loss.backward()
            opt.step()
        model.eval()
        with torch.no_grad():
            val = float(nn.functional.mse_loss(model(xvt), yvt))
        if val < best[0] or select == "last":
            best = (val, copy.deepcopy(model.state_dict()), epoch)
    model.load_state_dict(best[1])
    return model.eval(), {"val_mse_norm": round(best[0], 5), "best_epoch": best[2], "windows": len(x)}


def main(argv: list[str] | None = None) -> int:
    """CLI."""
    p = argparse.ArgumentParser(prog="bench/privileged_dagger.py", description=__doc__.split("\n\n")[0])
    p.add_argument("--contract-from", required=True, help="a policy or privileged checkpoint of the built-in world (action limits, goal)")
    p.add_argument("--out", required=True)
    p.add_argument("--bc-worlds", type=int, default=96)
    p.add_argument("--val-worlds", type=int, default=10)
    p.add_argument("--dagger-worlds", type=int, default=60)
    p.add_argument("--rounds", type=int, default=2)
    p.add_argument("--epochs", type=int, default=30)
    p.add_argument("--ticks", type=int, default=80)
    p.add_argument("--select", choices=("val", "last"), default="val",
                   help="keep the epoch with the lowest validation MSE on expert worlds (default) or the last one")
    p.add_argument("--expert-margin", type=float, nargs=2, metavar=("STATIC_M", "PEDESTRIAN_M"),
                   help="the expert's DWA clearance margins for labels and its own driving (default: 0.05 0.10)")
    p.add_argument("--inputs", help="comma list of the input groups the MLP sees, goal among them (an ablation; "
                   "default: all of training.evaluation.privileged.FEATURE_GROUPS)")
    args = p.parse_args(argv)
    if min(args.bc_worlds, args.val_worlds, args.epochs) < 1 or args.rounds < 0 or args.dagger_worlds < 1:
        print("bench/privileged_dagger.py: --bc-worlds, --val-worlds, --dagger-worlds, --epochs >= 1 and --rounds >= 0",
              file=sys.stderr)
        return 2
    if args.ticks < TAU_P + HORIZON:
        print(f"bench/privileged_dagger.py: --ticks must be >= {TAU_P + HORIZON}", file=sys.stderr)
        return 2
    import torch

    from training.checkpoint import Checkpoint, load_checkpoint, save_checkpoint
    from training.errors import UserError
    from training.evaluation.privileged import PRIVILEGED_KIND, group_columns
    from training.world.synth import world_seed

    torch.set_num_threads(1)
    try:
        contract = load_checkpoint(args.contract_from).contract_obj()
    except UserError as exc:
        print(f"bench/privileged_dagger.py: --contract-from: {exc}", file=sys.stderr)
        return 2
    inputs = tuple(args.inputs.split(",")) if args.inputs else None
    if inputs:
        try:
            group_columns(inputs, TAU_P)  # refuses unknown or repeated groups and a missing goal
        except UserError as exc:
            print(f"bench/privileged_dagger.py: --inputs: {exc}", file=sys.stderr)
            return 2
    spec, out, t0 = contract.actions, Path(args.out), time.perf_counter()
    margins = dict(zip(("static_margin", "ped_margin"), args.expert_margin, strict=True)) if args.expert_margin else None

    def runs(seed: int, n: int, policy=None, beta: float = 1.0) -> tuple[np.ndarray, np.ndarray]:  # noqa: ANN001
        parts = [run_world(world_seed(seed, i), args.ticks, spec, policy, beta, margins) for i in range(n)]
        return np.concatenate([a for a, _ in parts]), np.concatenate([b for _, b in parts])

    def save(model, stage: str, info: dict) -> None:  # noqa: ANN001
        save_checkpoint(out / stage / "privileged-mlp.safetensors", Checkpoint(
            kind=PRIVILEGED_KIND, state={k: v.detach() for k, v in model.state_dict().items()},
            config={"hidden": HIDDEN, "bench": "privileged_dagger", **vars(args)}, contract=contract.to_dict(),
            metrics=info, extra={"tau_p": TAU_P}))  # fmt: skip
        print(json.dumps({"stage": stage, **info, "elapsed_s": round(time.perf_counter() - t0, 1)}), flush=True)

    xv, yv = runs(VAL_SEED, args.val_worlds)
    x, y = runs(BC_SEED, args.bc_worlds)
    model, info = train(x, y, xv, yv, args.epochs, select=args.select, inputs=inputs)
    save(model, "bc", info)
    for r in range(1, args.rounds + 1):
        beta = 0.5**r
        xd, yd = runs(BC_SEED + 10 * r, args.dagger_worlds, model, beta)
        x, y = np.concatenate([x, xd]), np.concatenate([y, yd])
        model, info = train(x, y, xv, yv, args.epochs, select=args.select, inputs=inputs)
        save(model, f"dagger{r}", {**info, "beta": beta})
    return 0


if __name__ == "__main__":
    sys.exit(main())
