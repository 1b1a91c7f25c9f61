"""TorchRL ``LossModule``s of the three brains."""

from physiflow.losses.tracking import LinearSchedule, TrackingPPOBCLoss, teacher_ppo_loss

__all__ = ["LinearSchedule", "TrackingPPOBCLoss", "teacher_ppo_loss"]
