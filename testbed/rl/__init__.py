"""Local driving agents: observation encoder, reward, TD3+BC, kinematic decoder, baseline planner, bundles."""
