"""MOSAIC's policy: SAC's actor and critic pair for r_hat, plus a second critic pair for u_hat = exp(-u / kappa)."""

from stable_baselines3.common.type_aliases import Schedule
from stable_baselines3.sac.policies import SACPolicy


class MOSAICPolicy(SACPolicy):
    """
    ``SACPolicy`` with one more critic pair and its target.

    ``critic`` / ``critic_target`` (SAC's own, so SB3 tooling keeps working) estimate ``Q_r(s, a)`` of the env reward
    r_hat; ``critic_u`` / ``critic_u_target`` estimate ``Q_u(s, a)`` of ``u_hat = exp(-u / kappa)``. Each pair has its
    own optimizer. Constructor arguments are ``SACPolicy``'s; both critic pairs use ``net_arch["qf"]``.
    """

    def _build(self, lr_schedule: Schedule) -> None:
        super()._build(lr_schedule)
        if self.share_features_extractor:
            self.critic_u = self.make_critic(features_extractor=self.actor.features_extractor)
            critic_u_parameters = [p for name, p in self.critic_u.named_parameters() if "features_extractor" not in name]
        else:
            self.critic_u = self.make_critic(features_extractor=None)
            critic_u_parameters = list(self.critic_u.parameters())
        self.critic_u_target = self.make_critic(features_extractor=None)
        self.critic_u_target.load_state_dict(self.critic_u.state_dict())
        self.critic_u.optimizer = self.optimizer_class(
            critic_u_parameters,
            lr=lr_schedule(1),  # type: ignore[call-arg]
            **self.optimizer_kwargs,
        )
        self.critic_u_target.set_training_mode(False)

    def set_training_mode(self, mode: bool) -> None:
        super().set_training_mode(mode)
        self.critic_u.set_training_mode(mode)


MlpPolicy = MOSAICPolicy
