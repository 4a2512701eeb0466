"""Plot few-shot success per checkpoint and training-rollout start success for several
`savla experiment scan_few_shot` run folders (one seed each) in one figure.

    python scripts/plot_few_shot_seeds.py OUT.png RUN_DIR [RUN_DIR ...]
"""
import json, sys
import numpy as np
import matplotlib
matplotlib.use("Agg")
import matplotlib.pyplot as plt

out, runs = sys.argv[1], sys.argv[2:]
fig, ax = plt.subplots(1, 2, figsize=(10, 3.6))
few_all = []
for path in runs:
    r = json.load(open(f"{path}/results.json"))
    for seed, s in r["arms"][0]["seeds"].items():
        steps = [p["step"] for p in s["eval_curve"]]
        few = np.array([p["few_shot"]["success_rate"] for p in s["eval_curve"]])
        n = s["eval_curve"][0]["few_shot"]["episodes"]
        few_all.append(few)
        ax[0].plot(steps, few, marker="o", alpha=0.6, label=f"seed {seed} (n={n} per point)")
        tc = s["train_curve"]
        st = np.array([t["rollout/start_success_rate"] for t in tc])
        w = 10
        ax[1].plot([tc[i]["step"] + w / 2 for i in range(0, len(st), w)], [st[i:i + w].mean() for i in range(0, len(st), w)],
                   marker="o", alpha=0.6, label=f"seed {seed}")
ax[0].plot(steps, np.mean(few_all, axis=0), color="k", lw=2, label="mean over seeds")
ax[0].set(xlabel="RL iteration", ylabel="success rate", title=f"few-shot: training starts, {n} plays per point (ODE)", ylim=(0.2, 0.7))
ax[1].set(xlabel="RL iteration", ylabel="success rate", title="training rollouts (with noise), 10-iteration means", ylim=(0.1, 0.5))
for a in ax:
    a.grid(alpha=0.3)
    a.legend(fontsize=7)
fig.tight_layout()
fig.savefig(out, dpi=100)
print(out)
