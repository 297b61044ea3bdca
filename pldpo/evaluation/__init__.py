"""Evaluation of driving policies: offline checks on dataset rows, and closed-loop driving.

Offline: ``scoring`` (candidate log-probs), ``offline_eval`` (ranking checks per text condition),
``action_check`` (greedy generated actions against the expert). Closed loop: ``agents``,
``closed_loop`` (suite and runner), ``leaderboard`` (driving scores), ``experiments`` (the paper's
configurations table), ``paired_stats`` (paired bootstrap CIs), ``route_plot`` (drive pictures).
"""
