"""LIBERO through ReGuide: the paper's composition cells as BDDL problems, an openpi-style LIBERO
client with the oracle side channel, and LIBERO-layout demonstrations for the statistics.

Runs in LIBERO's own virtual environment (``make env-libero``), which holds LIBERO's MuJoCo and
only the parts of this project that do not need ours (the wire codec, the report).
"""
