"""Rerun telemetry, both sides, and the analysis that reads it back.

- ``rerun_io``: the plumbing both sides share (modes, the logger thread, the blueprint);
- ``client``: kf-client's per-step logging (camera, point cloud, state, actions, env events);
- ``server``: kf-serve's per-chunk logging (v_inv / v_var energies, one recording per client session);
- ``analysis``: the decomposition's numbers, numpy only (kf-eval computes them for its episodes);
- ``analyze``: ``kf-analyze``, the same numbers and a figure from recordings.

Rerun itself is imported only when a recording is made or read (the ``viz`` / ``server`` extras)."""
