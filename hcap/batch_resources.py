"""What each take of a batch declares to Ray by default (:mod:`hcap.batch`, ``hcap batch``).

A module of its own, apart from the :mod:`hcap.batch` package (which imports the whole capture), so
that the command line's parser shows these defaults without importing it.
"""

#: CPUs a take declares.  A capture runs its fit on one core (one torch thread: the per-frame problems
#: are small) and segments the depth frames in a second process beside it, at about a third of the
#: fit's time a frame; a take that declared two cores would leave the second mostly idle.
CPUS_PER_TAKE = 1.0
#: Memory a take declares (MB), for Ray's scheduling: a capture's process peaked at ~0.53 GB and its
#: depth-segmentation process at ~0.3 GB on 320x240 simulated sessions (TakeResult.peak_rss_mb and
#: child_peak_rss_mb; docs/batch.md), so 1.5 GB leaves room for longer and larger takes.
MEMORY_PER_TAKE_MB = 1536
#: Times a take is started again after its worker was lost (a killed process, a lost node).  A take's
#: own failure (bad input, a failing stage) is not retried: it would fail the same way.
MAX_RETRIES = 3
