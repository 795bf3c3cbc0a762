"""Realistic raw-log simulator with known truth (``uscenes-tools synth``).

A scene is a seabed height field with structures (pilings, quay walls, rocks, a wreck-like
hull, reef mounds), flown through by an ROV on a smooth 6-DoF trajectory. Both sensors are
ray cast exactly against the scene mesh with open3d (``caster``). Modules, one per model:

- ``water``: per-session water, light and seabed conditions (session 4 is the odd one out);
- ``layout``, ``meshes``, ``world``, ``noise``: structures around the path, their meshes and
  materials; ``trajectory``: transects, orbits, approach and turn;
- ``camera``, ``render``, ``textures``: pinhole + plumb_bob camera, underwater image
  formation, procedural textures -> JPEG;
- ``sonar``: Water Linked Sonar 3D-15 (256 x 64 beams, 90 x 40 deg, first return to 15 m);
- ``dvl``: the published, drifting dead-reckoning pose (the true one is kept in the truth);
- ``faults``: schedules, latencies, device-clock offset, dropped and duplicated messages.

``scene.simulate_scene`` produces a typed ``SceneRecording`` (messages sorted by log time,
``recording``) and a ``SceneTruth`` (``truth``); ``synth.synthesize`` writes them for many
sessions and scenes with the project's ``LogWriter`` plus a manifest (``manifest``).
``oracle.oracle_bev`` is the BEV occupancy a perfect sensor would give for one RGB frame;
``figures`` draws the picture of docs/sensor_models.md, which describes all models.
"""
