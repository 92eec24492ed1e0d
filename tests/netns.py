"""The private network namespace of the benchmarks, for the tests that drive ur_rtde."""

from vscbf_service.bench.netns import PrivateNetwork, available

__all__ = ["PrivateNetwork", "available"]
