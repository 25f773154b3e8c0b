"""The benchmarks, one question a module: `python -m bench NAME [args...]` from the repository root.

`python -m bench` lists them. Helpers that are no bench: loadgen (a server and
wrk), checkout (another checkout's code, `--checkout DIR`), timing.
"""

# In the order `python -m bench` lists them: in process, then over HTTP, then the paper and the checks.
BENCHES = (
    "solver",
    "tanh",
    "stack",
    "amortized",
    "layouts",
    "depth_floor",
    "filter_speed",
    "filter_accuracy",
    "attitude",
    "calibration",
    "service",
    "grpc",
    "ab",
    "tracking",
    "isolation",
    "streams",
    "exports",
    "ugps",
    "start",
    "reload",
    "soak",
    "paper_tables",
    "reference",
)
