"""Running the AVSI policies on a da Vinci Research Kit: the ``avsi-dvrk`` command.

A top-level package, not part of ``avsi_gym``, because ``avsi-dvrk run`` loads
policies (``policies.loading``) and imports point one way: avsi_gym <- policies
<- train / eval / deploy. Everything that needs no policy (arms, safety,
cameras, observation mapping, the runner loop, check, replay, the
simulator-backed dVRK) lives in ``avsi_gym.dvrk``; this package only adds the
policy loading and the command line.
"""
