"""How v2r runs: threads and devices, forked children for work ahead and for native code that
can crash, the benchmark's executors, interrupts, lazy imports and the files shipped beside the code."""
