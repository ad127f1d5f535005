"""A robot's or a phone's own recordings in, and answers out: ROS bags, trajectory files and captures.

Each reader yields :class:`~textinplace.recordings.track.Frame` (time, pose, image) in time order;
:func:`~textinplace.recordings.runs.write_run` selects and writes them in the evaluation layout.
"""
