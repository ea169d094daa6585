"""Actor-critic training (section 3.3): ACKTR (K-FAC), A2C, PPO over the decoupled network."""
