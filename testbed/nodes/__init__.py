"""RSU, CAV, cloud and world as processes over zenoh, and the orchestrator (``ldt run``)."""
