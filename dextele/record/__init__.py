"""Recorded demonstrations: teleop sessions as episodes of a LeRobot v3.0 dataset.

* :mod:`dextele.record.layout`: the layout (paths, features, statistics).
* :mod:`dextele.record.writer`: :class:`~dextele.record.writer.EpisodeRecorder`, the loop's sink behind
  ``dextele teleop --record DIR``.
* :mod:`dextele.record.reader`: :func:`~dextele.record.reader.open_dataset`, what ``dextele replay DIR`` reads.
"""
