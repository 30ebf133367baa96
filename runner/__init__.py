"""The DAG runner: pipeline.yaml loading and validation, caching, executors, outputs.

All I/O of a run lives here (reading recordings through ``ingest``, the cache, the output
folders); the stages stay pure.
"""
