"""TorchRL ``LossModule``s of the three brains (imported from their modules when first used)."""

from physiflow.exports import lazy_exports

_HOMES = {
    "LinearSchedule": "tracking", "TrackingPPOBCLoss": "tracking", "teacher_ppo_loss": "tracking",
    "asymmetric_ppo_loss": "tracking",
    "CVAECurriculumLoss": "intent", "CurriculumWeights": "intent",
    "MotionChunkLoss": "flow", "FlowMatchingLoss": "flow", "DDPMLoss": "flow", "AutoregressiveLoss": "flow",
    "StateNoise": "flow", "perturb_state": "flow", "perturbed_samples": "flow",
    "PhysicsAwareFinetuneLoss": "physics", "LatentVerbBCLoss": "leverb", "TaskReadoutLoss": "readout",
}  # fmt: skip
__getattr__, __all__ = lazy_exports("physiflow.losses", _HOMES)
