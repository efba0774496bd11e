"""Stage `rollout`: the learned feedback applied to fresh particles, and the metrics against the target."""
