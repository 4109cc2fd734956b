"""Evaluation of the paper's experiments (Table IV, friction, range of motion, followers).

``metrics``: pure functions on an EpisodeLog; ``experiments``: the episodes of each experiment;
``report``: Markdown / CSV / JSON / PNG output; ``python -m wbcl_jax.eval``: the command line.
Definitions: docs/results.md.
"""
