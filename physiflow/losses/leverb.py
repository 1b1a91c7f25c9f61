"""The LeVERB-style baseline's loss: behaviour cloning of the expert's joint targets (DAgger's refit)."""

from __future__ import annotations

from dataclasses import dataclass

from tensordict import TensorDict, TensorDictBase
from torchrl.objectives import LossModule


class LatentVerbBCLoss(LossModule):
    """``loss_bc``: the mean squared error between ``policy(input)`` and the expert's action.

    Keys (``set_keys``): ``input`` ``[B, latent + proprio]`` (``cat(z_vl, proprioception)``) and ``target``
    ``[B, 29]`` (the expert's joint targets).
    """

    @dataclass
    class _AcceptedKeys:
        """Input keys: the policy's input and the expert's action."""

        input: str = "input"
        target: str = "target"

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys
    out_keys = ("loss_bc",)

    def __init__(self, policy):
        super().__init__()
        self.policy = policy

    @property
    def in_keys(self) -> list:
        return [self.tensor_keys.input, self.tensor_keys.target]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        k = self.tensor_keys
        error = self.policy(tensordict.get(k.input)) - tensordict.get(k.target)
        return TensorDict({"loss_bc": error.square().mean()})
