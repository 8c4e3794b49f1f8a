"""The hybrid driving loop and the paper's experiment matrix."""
