"""Writers of datasets: expert collection in simulation (`collect`) and the Minari (D4RL) import
(`minari`), both into the zarr replay buffer of fastdp.data.

May import fastdp.envs and fastdp.data.
"""
