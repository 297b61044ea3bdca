"""The contracts the rest of the toolkit reads: the scene, the vocabulary, the action text, the dataset.

``scene`` (scene JSON loader and validator), ``vocab`` (kinds, commands, scene types, conditions;
``SCHEMA_VERSION`` of the scene JSON), ``actions`` (the action text and its numbers),
``dataset_io`` (dataset columns, chunks, the Hugging Face dataset, exports).
"""
