"""External peer baselines run outside sb3_hip3's environment: d3rlpy 2.8's Cal-QL and IQL, in a venv of their own."""

from sb3_hip3.peers.d3rlpy_peer import (
    D3RLPY_ALGOS,
    d3rlpy_venv_ready,
    default_venv_path,
    ensure_d3rlpy_venv,
    read_records,
    run_d3rlpy,
)

__all__ = [
    "D3RLPY_ALGOS",
    "d3rlpy_venv_ready",
    "default_venv_path",
    "ensure_d3rlpy_venv",
    "read_records",
    "run_d3rlpy",
]
