"""Running trained policies on a rig (collect eval)."""
