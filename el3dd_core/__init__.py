"""el3dd: language-conditioned 3D diffusion policies on CALVIN.

``from el3dd_core import Policy`` gives ``el3dd_core.policy.inference.Policy``, a trained policy for a
loop of one's own (``Policy.from_pretrained``, ``reset``, ``select_action``; docs/policy.md). It is
imported on first use, so that importing el3dd_core does not import torch.
"""

__all__ = ["Policy"]


def __getattr__(name: str):
    if name == "Policy":
        from el3dd_core.policy.inference import Policy

        return Policy
    raise AttributeError(f"module 'el3dd_core' has no attribute {name!r}")


def __dir__():
    return sorted(list(globals()) + __all__)
