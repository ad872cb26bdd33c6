"""Learning agents: networks, observation normaliser, REDQ, replay buffer, classifier, residual."""
