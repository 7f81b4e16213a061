"""Dataset-scale retargeting (``dextele batch``) and the executors that ``batch``, ``eval`` and
``grasp bench`` share (docs/batch.md)."""
