import dataclasses, json, sys, math
import numpy as np, torch
from torchrl.envs.utils import step_mdp
from physiflow.eval.tasks import *  # noqa
from physiflow.eval import tasks as T
from physiflow.modules.system import PhysiFlowSystem
import physiflow.modules.readout as R
from physiflow.motion.tasks import ORACLE_SIDE, ORACLE_GOAL, ORACLE_PROGRESS
FEATS = []
_orig = R.oracle_layout
FIRST = []
def _logged(task, goal, side, *a, **k):
    if not FIRST:
        FIRST.append(torch.where(side == 0, torch.ones_like(side), torch.sign(side)))
    side = FIRST[0]
    out = _orig(task, goal, side, *a, **k)
    FEATS.append((out[0] if isinstance(out, tuple) else out).detach().clone())
    return out
R.oracle_layout = _logged
import os
_cp = R.carry_pointed
NEAR = float(os.environ.get('NEAR', '1.3'))
R.carry_pointed = lambda seen, memory, odometry, **k: _cp(seen, memory, odometry, near_m=NEAR)

variant, mode, task, n = sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4])
system = PhysiFlowSystem.load()
policy = system.policy(variant, mode)
torch.manual_seed(0)
env = T.hierarchical_env(T.make_env("scene", num_envs=n, scene_task=task, mode=T.scene_mode(mode),
        from_pixels=system.reads_pixels, **system.scene_views, seed=0,
        randomization=T.NO_RANDOMIZATION, pd_gains=system.tracker.config.pd_gains), policy)
dm = env.base_env.envs
finished = torch.zeros(n, dtype=torch.bool)
td = env.reset()
while not finished.all():
    td = env.step(policy(td).set("_step", ~finished.reshape(-1, 1)))
    done = td["next"]["done"].reshape(-1).cpu() & ~finished
    finished |= done
    td = step_mdp(td)
out = []
for i, e in enumerate(dm):
    t = e.task
    traj = t.trajectory
    ref = t.reference
    meta = t.motion.metadata
    res = t.evaluate()
    def swept(xy):
        rel = xy - np.asarray(meta["item_position"])
        return np.degrees(np.unwrap(np.arctan2(rel[:, 1], rel[:, 0])) - math.atan2(rel[0,1], rel[0,0]))
    def dist(xy): return np.linalg.norm(xy - np.asarray(meta["item_position"]), axis=1)
    rx, gx = traj[:, :2], ref.root_pos[:, :2]
    sr, sg = swept(rx), swept(gx)
    dr, dg = dist(rx), dist(gx)
    spd = np.linalg.norm(np.diff(rx, axis=0), axis=1) * 50
    gspd = np.linalg.norm(np.diff(gx, axis=0), axis=1) * 50
    F = torch.stack(FEATS)[:, i]
    print(f"ep {i} success {res['success']} swept {res.get('swept_deg'):.0f} radius {meta['radius']:.2f} steps {len(traj)} gt {len(gx)}")
    for k in range(0, len(traj), 100):
        kg = min(k, len(gx) - 1)
        print(f"  t {k/50:5.1f}  robot d {dr[k]:.2f} swept {sr[k]:6.0f} v {spd[min(k, len(spd)-1)]:.2f} | gt d {dg[kg]:.2f} swept {sg[kg]:6.0f} v {gspd[min(kg,len(gspd)-1)]:.2f} | side {F[k//5, ORACLE_SIDE]:+.0f} goal {F[k//5, ORACLE_GOAL].norm():.2f} swept {360*F[k//5, ORACLE_PROGRESS][1]:6.0f}")
