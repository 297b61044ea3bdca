"""The house both packages stand on: ``data_gen`` (the preference-data generator) and ``pldpo``
(training and evaluation) import it; it imports neither.

``config`` — typed config dataclasses <-> YAML, dotted ``KEY=VALUE`` overrides, atomic writes;
``plots`` — the one way a figure is written to disk.
"""
