"""forcerig.rig: the command line and what it runs, in one layer per subpackage.

``cli`` (the command) > ``experiments`` (a row, the demo, a sweep, the paper, a replay) >
``launch`` (the orchestrator, its set-up and hosts, the pool and the Dask engine) >
``recording`` (the log, Foxglove's view, the live state) > ``judging`` (the paper's rows:
theory against measurement) > ``metrics`` (a log read into columns, its figures) and
``reference`` (the scenario reference) > ``scenario`` and ``contract`` (the wire
contract); the order is held by the import contracts of pyproject.toml.
"""
