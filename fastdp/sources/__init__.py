"""Writers of datasets: expert collection in simulation and the Minari (D4RL) import.

May import fastdp.envs and fastdp.data.
"""
