//! The Bayesian value network (burn): parameters, training loop, posterior sampling.
