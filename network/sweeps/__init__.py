"""``ncs sweep``: many independent, deterministic runs of scenarios x a grid x seeds.

* :mod:`network.sweeps.spec` reads a sweep spec (TOML) and expands it into configurations,
  each a resolved scenario (validated by the scenario loader itself) with a seed, a number of
  steps and a stable ``config_hash``;
* :mod:`network.sweeps.runner` runs them on a local worker pool or a Ray cluster, in process
  (:func:`recordings.virtual_run.in_process_summary`) or as real ``ncs run`` processes,
  journals each result as it finishes and writes ``results.parquet``; a rerun resumes by
  ``config_hash``;
* the verb is :mod:`network.cli.sweep`, with the other verbs.

The fronts (communication against Jp) are computed by :mod:`recordings.fronts` and drawn by
:mod:`recordings.fronts_plots`.
"""
