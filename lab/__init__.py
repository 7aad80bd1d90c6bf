"""Tools that need both sides: the virtual-time cluster (learner and engine together)."""
