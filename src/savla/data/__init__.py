"""Demonstration data: LIBERO-layout HDF5 files, normalisation statistics, the SFT dataset.

``savla.data.dataset`` (torch) and ``savla.data.collect`` (runs envs) are imported explicitly so
that reading a demo file needs neither torch nor a simulator.
"""

from savla.data.episode import Episode, EpisodeRecorder
from savla.data.hdf5 import DemoFileInfo, DemoSummary, DemoWriter, inspect_demos, read_demos, write_demos
from savla.data.stats import ArrayStats, NormStats, compute_stats, stats_from_arrays

__all__ = [
    "ArrayStats",
    "DemoFileInfo",
    "DemoSummary",
    "DemoWriter",
    "Episode",
    "EpisodeRecorder",
    "NormStats",
    "compute_stats",
    "inspect_demos",
    "read_demos",
    "stats_from_arrays",
    "write_demos",
]
