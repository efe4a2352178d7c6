"""Does a dexart policy read the object's place from the point cloud, or its own past motion? (a script)

    python experiments/diag_dexart_perception.py --ckpt runs/laptop/ckpt --data data/laptop.zarr --env dexart-laptop \
        --demo-seed 1000 --out results/experiments/diag_laptop_perception.json

1. Probes (5-fold cross-validated ridge regression over the demonstrations' first steps) to the object's
   x, y (read from the env, reset with each demonstration's seed, ``demo_seed + i``: kf-collect's attempt
   seeds when every attempt succeeded, checked against the stored first cloud): from the raw first cloud,
   from the policy's pooled point-cloud feature, and from its fused conditioning c_obs. Error against the
   spread of the object's position (std): a probe well below the spread means the information is there.
2. Counterfactual (the "copycat" test): at steps t of the approach, the policy gets the state history of
   demonstration A with the point clouds of demonstration B. Its first action's base dims (ARTx, ARTy,
   ARTz) are regressed on the expert's actions of A and of B at t: a policy that reads the scene follows B
   (weight on B near 1), one that continues its own motion from proprioception follows A.
3. The state -> command gain (d commanded base target / d recorded base position, 1 cm moves): near 0
   for a policy that reads the scene and corrects, near 1 for one that copies its own position.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch


def object_xy(env_id: str, seeds, first_clouds) -> tuple[np.ndarray, list[int], float]:
    from koopmanflow.envs import make_env

    env = make_env(env_id)
    xy, inst, err = [], [], 0.0
    try:
        for s, pc in zip(seeds, first_clouds):
            obs, info = env.reset(seed=int(s))
            u = env.unwrapped
            xy.append(np.asarray(u.data.xpos[u.instance.object_body][:2], np.float64))
            inst.append(int(info.get("instance", -1)))
            err = max(err, float(np.abs(obs["point_cloud"] - pc).max()))
    finally:
        env.close()
    return np.stack(xy), inst, err


def ridge_cv(X: np.ndarray, Y: np.ndarray, lam: float, folds: int = 5, seed: int = 0) -> float:
    """RMSE (per axis, averaged) of a ridge regression X -> Y over ``folds`` folds (standardised X)."""
    rng = np.random.default_rng(seed)
    idx = rng.permutation(len(X))
    pred = np.zeros_like(Y)
    for f in range(folds):
        te = idx[f::folds]
        tr = np.setdiff1d(idx, te)
        mu, sd = X[tr].mean(0), X[tr].std(0) + 1e-8
        A = (X[tr] - mu) / sd
        ym = Y[tr].mean(0)
        W = np.linalg.solve(A.T @ A + lam * np.eye(A.shape[1]), A.T @ (Y[tr] - ym))
        pred[te] = ((X[te] - mu) / sd) @ W + ym
    return float(np.sqrt(((pred - Y) ** 2).mean()))


def best_ridge(X, Y) -> dict:
    res = {str(lam): ridge_cv(X, Y, lam) for lam in (0.1, 1.0, 10.0, 100.0, 1000.0)}
    lam = min(res, key=res.get)
    return {"rmse_m": res[lam], "lambda": float(lam), "by_lambda": res}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--ckpt", required=True)
    ap.add_argument("--data", required=True)
    ap.add_argument("--env", required=True)
    ap.add_argument("--demo-seed", type=int, default=1000, help="kf-collect --seed of the data")
    ap.add_argument("--steps", type=int, nargs="+", default=[0, 10, 25, 40])
    ap.add_argument("--pairs", type=int, default=200)
    ap.add_argument("--out", required=True)
    a = ap.parse_args()
    from koopmanflow.policy.dataset import load_replay_buffer
    from koopmanflow.policy.runtime import PolicyRuntime

    torch.set_num_threads(1)
    rt = PolicyRuntime.load(Path(a.ckpt) / "ckpt" if (Path(a.ckpt) / "ckpt").exists() else a.ckpt)
    buf = load_replay_buffer(a.data)
    starts = np.r_[0, buf.episode_ends[:-1]]
    n = buf.n_episodes
    first = buf.data["point_cloud"][starts]
    xy, inst, mismatch = object_xy(a.env, a.demo_seed + np.arange(n), first)
    res: dict = {"ckpt": a.ckpt, "data": a.data, "env": a.env, "episodes": n, "first_cloud_max_mismatch_m": mismatch,
                 "object_xy_std_m": xy.std(0).tolist(), "object_xy_spread_rms_m": float(np.sqrt(xy.var(0).mean()))}
    if mismatch > 1e-4:
        print(f"warning: the env's first cloud differs from the stored one by up to {mismatch:.3g} m: the seed mapping is off")

    # 1. probes at the first step
    S = rt.n_obs_steps
    obs = {"agent_pos": np.repeat(buf.data["agent_pos"][starts][:, None], S, 1),
           "point_cloud": np.repeat(first[:, None], S, 1)}
    model, norm = rt.model, rt.normalizer
    with torch.no_grad():
        t_obs = {k: norm.normalize(k, torch.from_numpy(v)) for k, v in obs.items()}
        pooled, _ = model.obs_encoder.pc(t_obs["point_cloud"])
        c_obs, _ = model.encode_obs(t_obs)
    res["probe_raw_cloud"] = best_ridge(first.reshape(n, -1).astype(np.float64), xy)
    res["probe_raw_cloud_sorted_xyz"] = best_ridge(np.sort(first, axis=1).reshape(n, -1).astype(np.float64), xy)
    res["probe_pooled_pc_feature"] = best_ridge(pooled[:, -1].numpy().astype(np.float64), xy)
    res["probe_c_obs"] = best_ridge(c_obs.numpy().astype(np.float64), xy)
    res["probe_mean_predictor_rmse_m"] = float(np.sqrt(xy.var(0).mean()))
    print(f"object x,y spread (rms) {res['object_xy_spread_rms_m'] * 100:.2f} cm; probe rmse: raw cloud "
          f"{res['probe_raw_cloud']['rmse_m'] * 100:.2f} cm, sorted {res['probe_raw_cloud_sorted_xyz']['rmse_m'] * 100:.2f} cm, "
          f"pooled feature {res['probe_pooled_pc_feature']['rmse_m'] * 100:.2f} cm, "
          f"c_obs {res['probe_c_obs']['rmse_m'] * 100:.2f} cm", flush=True)

    # 2. counterfactual: state of A, clouds of B
    rng = np.random.default_rng(0)
    res["counterfactual"] = {}
    for t in a.steps:
        A = rng.integers(0, n, a.pairs)
        B = (A + rng.integers(1, n, a.pairs)) % n
        hist = np.clip(t + np.arange(-S + 1, 1), 0, None)
        st = buf.data["agent_pos"][starts[A][:, None] + hist]
        pc = buf.data["point_cloud"][starts[B][:, None] + hist]
        out = rt.predict({"agent_pos": st, "point_cloud": pc}, nfe=1, seeds=list(range(a.pairs)))
        pred = out["actions"][:, 0, :3].astype(np.float64)
        aA = buf.data["action"][starts[A] + t][:, :3].astype(np.float64)
        aB = buf.data["action"][starts[B] + t][:, :3].astype(np.float64)
        # the same observation pair unmixed: the policy's own accuracy at t
        own = rt.predict({"agent_pos": buf.data["agent_pos"][starts[B][:, None] + hist], "point_cloud": pc}, nfe=1,
                         seeds=list(range(a.pairs)))["actions"][:, 0, :3].astype(np.float64)
        # steps: the command's change from the last one (the absolute command is mostly the hand's own place)
        pA = buf.data["action"][starts[A] + max(t - 1, 0)][:, :3].astype(np.float64)
        pB = buf.data["action"][starts[B] + max(t - 1, 0)][:, :3].astype(np.float64)
        per_axis = []
        for ax in range(3):
            X = np.stack([aA[:, ax], aB[:, ax], np.ones(a.pairs)], 1)
            coef, *_ = np.linalg.lstsq(X, pred[:, ax], rcond=None)
            Xd = np.stack([aA[:, ax] - pA[:, ax], aB[:, ax] - pB[:, ax], np.ones(a.pairs)], 1)
            cd, *_ = np.linalg.lstsq(Xd, pred[:, ax] - pA[:, ax], rcond=None)
            per_axis.append({"weight_state_episode": float(coef[0]), "weight_cloud_episode": float(coef[1]),
                             "step_weight_state_episode": float(cd[0]), "step_weight_cloud_episode": float(cd[1]),
                             "spread_of_expert_action": float(np.std(aB[:, ax])),
                             "spread_of_expert_step": float(np.std(aB[:, ax] - pB[:, ax]))})
        res["counterfactual"][str(t)] = {"axes": per_axis,
                                         "own_obs_rmse": float(np.sqrt(((own - aB) ** 2).mean())),
                                         "mixed_vs_state_episode_rmse": float(np.sqrt(((pred - aA) ** 2).mean())),
                                         "mixed_vs_cloud_episode_rmse": float(np.sqrt(((pred - aB) ** 2).mean()))}
        w = res["counterfactual"][str(t)]["axes"]
        fmt = lambda key: " ".join(f"{v[key]:.2f}" for v in w)  # noqa: E731
        print(f"t={t}: commands' weight (x y z) on the cloud's episode {fmt('weight_cloud_episode')}, on the state's "
              f"{fmt('weight_state_episode')}; steps' weight on the cloud's {fmt('step_weight_cloud_episode')}, on the "
              f"state's {fmt('step_weight_state_episode')}; own-obs base error "
              f"{res['counterfactual'][str(t)]['own_obs_rmse']:.4f} (action units)", flush=True)
    # 3. the state -> command gain: move the hand's recorded base position by 1 cm (every history step) and
    #    see how far the commanded base target moves. A policy that reads the object keeps its target (gain
    #    near 0: it pulls the hand back); one that copies its own position moves it along (gain near 1: no
    #    restoring force, so closed-loop errors are never corrected).
    from koopmanflow.envs import make_env

    env = make_env(a.env)
    u = env.unwrapped
    half = (u.model.actuator_ctrlrange[:3, 1] - u.model.actuator_ctrlrange[:3, 0]) / 2
    env.close()
    res["state_gain"] = {}
    for t in a.steps:
        G = np.zeros(3)
        eps = range(min(n, 10))
        for ep in eps:
            hist = np.clip(t + np.arange(-S + 1, 1), 0, None) + starts[ep]
            obs = {"agent_pos": np.repeat(buf.data["agent_pos"][hist][None], 4, 0).copy(),
                   "point_cloud": np.repeat(buf.data["point_cloud"][hist][None], 4, 0)}
            for d in range(3):
                obs["agent_pos"][d + 1, :, d] += 0.01
            cmd = rt.predict(obs, nfe=1, seeds=[0] * 4)["actions"][:, 0, :3] * half  # metres of joint target
            G += np.array([(cmd[d + 1, d] - cmd[0, d]) / 0.01 for d in range(3)]) / len(eps)
        res["state_gain"][str(t)] = G.round(3).tolist()
        print(f"t={t}: d command / d position (x y z) {G.round(2).tolist()}", flush=True)
    res["date"] = time.strftime("%Y-%m-%d %H:%M")
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(res, indent=1) + "\n")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
