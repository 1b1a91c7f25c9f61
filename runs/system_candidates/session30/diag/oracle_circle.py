import sys, math, importlib.util
import numpy as np, torch
spec = importlib.util.spec_from_file_location("po", "examples/planner_oracle.py"); po = importlib.util.module_from_spec(spec); spec.loader.exec_module(po)
from physiflow.modules.flow import MotionFlowMatcher
from physiflow.modules.hierarchy import rollout_chunks
from physiflow.motion import synthesize
from physiflow.envs.scene import SceneConfig
from physiflow.robot.conventions import quat_yaw, unpack_state
flow = MotionFlowMatcher.load(sys.argv[1]).eval()
n = int(sys.argv[2])
held = [synthesize("navigate_circle", seed=po.HELD_OUT_SEED + i) for i in range(n)]
lengths = [SceneConfig().episode_steps(m.clip.num_frames) for m in held]
chunks = math.ceil(max(lengths) / po.EXECUTE)
start = torch.as_tensor(np.stack([m.clip.state[0] for m in held]), dtype=torch.float32)
lat = po.oracle_of(held, progress=True)
torch.manual_seed(0)
with torch.no_grad():
    ex = rollout_chunks(flow, start, lat, chunks=chunks, execute=po.EXECUTE, horizon=flow.config.chunk_frames)
for i, m in enumerate(held):
    s = unpack_state(torch.cat([start[i:i+1], ex[i, :lengths[i]]]).double())
    xy = s.root_pos[:, :2].numpy(); hd = np.degrees(np.unwrap(quat_yaw(s.root_quat).numpy()))
    item = np.asarray(m.metadata["item_position"]); rel = xy - item
    d = np.linalg.norm(rel, axis=1); sw = np.degrees(np.unwrap(np.arctan2(rel[:,1], rel[:,0]))); sw -= sw[0]
    g = m.clip.root_pos[:, :2] - item; gsw = np.degrees(np.unwrap(np.arctan2(g[:,1], g[:,0]))); gsw -= gsw[0]
    gh = np.degrees(np.unwrap(m.clip.heading))
    print(f"ep {i} dir {m.metadata['direction']} radius {m.metadata['radius']:.2f} final swept {sw[-1]:.0f}")
    for k in range(0, len(xy), 100):
        kg = min(k, len(g) - 1)
        print(f"  t {k/50:5.1f} d {d[k]:.2f} sw {sw[k]:6.0f} hd {hd[k]:6.0f} | gt d {np.linalg.norm(g[kg]):.2f} sw {gsw[kg]:6.0f} hd {gh[kg]:6.0f}")
