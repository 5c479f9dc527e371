"""SAC's tuned entropy temperature alpha: an upper bound (Table 6: "Max SAC alpha 1.0") and a learning rate of its own."""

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


def checked_temperature_learning_rate(value: float | None, name: str = "ent_coef_learning_rate") -> float | None:
    """``value`` as a float, or ``None`` (the learner's own ``learning_rate``); a clear error if it is not positive."""
    if value is None:
        return None
    if not value > 0:
        raise ValueError(f"{name} must be positive or None, got {value}")
    return float(value)


def fix_temperature_learning_rate(optimizer: th.optim.Optimizer, learning_rate: float) -> None:
    """
    Step ``optimizer`` (SB3's ``ent_coef_optimizer``) at ``learning_rate`` whatever SAC's schedule sets.

    Adam moves log alpha by at most about its learning rate per update, so a run of N updates can take alpha at most
    ``exp(-N lr)`` below where it starts: 4,000 updates at 3e-4 stop at 0.30. A scaled-down run keeps the temperature's
    reach with a larger rate for it alone. A pre-step hook, as :func:`cap_entropy_coefficient`'s: SB3's ``train``
    resets every optimizer's rate to ``lr_schedule`` before its steps, and the hook sets this one back before each.
    Not saved with the model: whoever builds the optimizer registers it again.

    :param optimizer: the temperature's optimizer.
    :param learning_rate: its rate, > 0.
    """
    if not learning_rate > 0:
        raise ValueError(f"The temperature's learning rate must be positive, got {learning_rate}")

    def set_rate(*_: object) -> None:
        for group in optimizer.param_groups:
            group["lr"] = learning_rate

    optimizer.register_step_pre_hook(set_rate)
    set_rate()
