"""The brains as ``TensorDictModule``s, and their composition.

Each name is imported from its module when first used (``from physiflow.modules import MotionFlowMatcher``),
so that importing one brain does not import the others' libraries (transformers for the CVAE and the flow
model)."""

from physiflow.exports import lazy_exports

_HOMES = {
    "MotionTracker": "tracker", "TrackerConfig": "tracker", "RunningNorm": "normalization",
    "IntentCVAE": "intent", "IntentCVAEConfig": "intent", "IntentPrior": "intent",
    "MotionFlowMatcher": "flow", "MotionDDPM": "flow", "MotionAutoregressive": "flow",
    "MotionGeneratorConfig": "flow", "FlowPath": "flow",
    "LatentVerbPolicy": "leverb", "TaskReadout": "readout", "TaskReadoutConfig": "readout",
    "HierarchicalPolicy": "hierarchy", "HierarchyConfig": "hierarchy", "hierarchical_env": "hierarchy",
    "PhysiFlowSystem": "system", "GroundTruthSystem": "system",
}  # fmt: skip
__getattr__, __all__ = lazy_exports("physiflow.modules", _HOMES)
