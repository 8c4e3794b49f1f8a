"""Work spread beyond one process pool: the cost of the Ray executor (``testbed.cluster.bench``).

The executors themselves are ``testbed.executors`` (a low layer: the matrix and the sweeps use them);
what measures them runs the matrix, so it sits above ``drive`` and ``rl``.
"""
