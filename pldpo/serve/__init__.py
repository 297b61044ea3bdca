"""``pldpo serve``: CSN text and the supervised policy as a local HTTP service (optional extra ``serve``).

For CARLA setups whose leaderboard runs in Python 3.7 / 3.8 (LMDrive, Bench2Drive): their agent
imports the standard-library client ``data_gen/carla_bridge/carla_client.py`` and calls this
service, which runs in pldpo's Python. Modules:

* :mod:`~pldpo.serve.settings` -- the ``serve:`` section of the agent config;
* :mod:`~pldpo.serve.schemas` -- the request / answer bodies (JSON schemas, version field);
* :mod:`~pldpo.serve.batcher` -- micro-batching of the model's queries across clients;
* :mod:`~pldpo.serve.service` -- sessions, /narrate, /act, /health without HTTP;
* :mod:`~pldpo.serve.app` -- the FastAPI app and the uvicorn server (latency log, port check).

See docs/carla.md.
"""
