"""benchmarks/program_profile.py: the device's busy time is the union of its events' intervals."""

from benchmarks.program_profile import busy_ns


def test_busy_time_counts_overlapping_and_nested_events_once():
  # [0, 10) and [5, 12) overlap: 12; [3, 4) lies inside; [20, 25) apart: 5; [25, 25) is empty
  assert busy_ns([(5, 12), (0, 10), (3, 4), (20, 25), (25, 25)]) == 17
  assert busy_ns([]) == 0
