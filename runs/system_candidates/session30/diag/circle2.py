import dataclasses, json, sys, math
import numpy as np, torch
from torchrl.envs.utils import step_mdp
from physiflow.eval.tasks import *  # noqa
from physiflow.eval import tasks as T
from physiflow.modules.system import PhysiFlowSystem
import physiflow.modules.readout as R
SIDES = []
_orig = R.oracle_layout
def _logged(task, goal, side, *a, **k):
    SIDES.append(side.detach().clone())
    return _orig(task, goal, side, *a, **k)
R.oracle_layout = _logged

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
    print(f"ep {i} success {res['success']} swept {res.get('swept_deg'):.0f} radius {meta['radius']:.2f} steps {len(traj)} gt {len(gx)}")
    for k in range(0, len(traj), 100):
        kg = min(k, len(gx) - 1)
        print(f"  t {k/50:5.1f}  robot d {dr[k]:.2f} swept {sr[k]:6.0f} v {spd[min(k, len(spd)-1)]:.2f} | gt d {dg[kg]:.2f} swept {sg[kg]:6.0f} v {gspd[min(kg,len(gspd)-1)]:.2f}")

if SIDES:
    S = torch.stack(SIDES)  # [calls, B]
    print('side calls', S.shape)
    for i in range(S.shape[1]):
        sg = torch.sign(S[:, i])
        flips = int((sg[1:] != sg[:-1]).sum())
        print(f'ep {i} side mean {S[:, i].mean():.3f} std {S[:, i].std():.3f} flips {flips} of {len(sg)} first {S[:5, i].tolist()}')
