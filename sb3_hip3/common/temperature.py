"""An upper bound on SAC's tuned entropy temperature alpha (Table 6: "Max SAC alpha 1.0"), which SB3's SAC lacks."""

import math

import torch as th


def cap_entropy_coefficient(optimizer: th.optim.Optimizer, log_ent_coef: th.Tensor, max_ent_coef: float) -> None:
    """
    Keep ``exp(log_ent_coef) <= max_ent_coef`` now and after every step of ``optimizer``.

    A post-step hook rather than a change to SAC's ``train``: SB3's loop stays as it is, and the bound holds after
    each of its temperature updates. The hook is not saved with the model; whoever builds the optimizer (e.g. in
    ``_setup_model``, which ``load`` also runs) registers it again.

    :param optimizer: the temperature's optimizer (SB3's ``ent_coef_optimizer``).
    :param log_ent_coef: the log-temperature it steps, shape (1,).
    :param max_ent_coef: the largest alpha, > 0.
    """
    if not max_ent_coef > 0:
        raise ValueError(f"max_ent_coef must be positive, got {max_ent_coef}")
    limit = math.log(max_ent_coef)

    def clamp(*_: object) -> None:
        with th.no_grad():
            log_ent_coef.clamp_(max=limit)

    optimizer.register_step_post_hook(clamp)
    clamp()
