"""Tools for describing a robot, for anyone writing a robot folder.

- :mod:`dextele.robot.parts.urdf`: a small URDF composer (primitive shapes, joints, stable text).
- :mod:`dextele.robot.parts.preview`: the ``preview.png`` of a robot folder (MuJoCo renders).

The built-in robots' own descriptions (their facts, the Inspire hand and the command that regenerates their
files) live beside the robot folders, in :mod:`dextele_plugins.robots.generate` and
:mod:`dextele_plugins.robots.inspire_hand`.
"""
