"""End-to-end pipelines built on the library, kept apart from it (as torchtune keeps its recipes):

``runner``        — the stage runner both pipelines use (hash key, resume, ``stage.json``, progress);
``common_stages`` — the stages both pipelines run (data, tiny model, training, vision, closed loop);
``demo``          — ``pldpo demo``: the whole chain on the embedded default;
``experiment``    — ``pldpo experiment``: the paper's experiment in miniature (``experiment_report`` writes its report).

The arrow points one way: the library (``pldpo.training``, ``pldpo.evaluation``, ``data_gen``) never imports
this package (tests/test_import_graph.py).
"""
