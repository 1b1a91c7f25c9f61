# %% [markdown]
# # The four stages end to end, and the LeVERB-style baseline
#
# Stage 1 loads the tracker (the shipped student by default; `examples/train_tracker.py` trains one), stage 2
# generates a VLA dataset and trains the intent CVAE, stage 3 trains the flow model on the CVAE prior's z_vl,
# stage 4 fine-tunes it through the frozen tracker, and the LeVERB-style baseline is trained by DAgger in
# the scenes. The trained system is saved to `OUT/system` for `python -m physiflow.eval tasks --system`.
#
# GPU-scale configuration: `--siglip google/siglip-base-patch16-224 --image-size 224 --episodes 5000
# --intent-steps 20000 --flow-steps 100000 --finetune-steps 5000 --paper-scale-flow --batch 128
# --leverb-iterations 20 --leverb-frames 100000` (and a tracker trained at scale with `--tracker`).

# %%
from __future__ import annotations

import json
import os

os.environ.setdefault("MUJOCO_GL", "egl")

from physiflow.trainers.system import SystemTrainingConfig, plot_training, system_training_parser, train_system

# %%
if __name__ == "__main__":
    parser = system_training_parser(__doc__)
    args = vars(parser.parse_args())
    out = args.pop("out")
    system, report = train_system(out, SystemTrainingConfig(**args))
    plot_training(report, out / "learning_curves.png")
    (out / "training_report.json").write_text(json.dumps(report, indent=2))
    print(json.dumps({k: v for k, v in report.items() if not k.endswith("curve")}, indent=2))
