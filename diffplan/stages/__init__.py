"""The five stages, one subpackage each: check, forward, train, rollout, report."""
