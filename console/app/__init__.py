"""The programs on top: ``vfconsole run``'s composition root and the headless trial.

* ``server.py``: the composition root — builds the rig, the :class:`~console.surface.Console`,
  the viser UI and the FastAPI app, starts and stops their threads.
* ``network.py``: loopback checks, binding, free ports, URLs.
* ``trial.py``: a headless trial (the loop against the simulator, a scripted surgeon).
* ``launch.py``: ``vfconsole run`` as a child process (tests, benches, scripts).

``console/cli.py`` parses the command line and calls these.
"""
