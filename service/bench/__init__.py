"""The benchmarks behind `derivscope bench`: each prints its own figures (text, JSON lines or
markdown); they build on service.core (and call the lab's tuner), never on service.live."""
