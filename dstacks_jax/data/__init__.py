"""Data layer: Episodes, HDF5 readers/writers (D4RL, Minari), normalisers, windows, sampler."""

from dstacks_jax.data.episodes import (
    DatasetError,
    Episodes,
    concatenate_episodes,
    split_by_episode,
)
from dstacks_jax.data.hdf5 import (
    check_dims,
    load_episodes,
    read_d4rl_hdf5,
    read_minari,
    write_d4rl_hdf5,
    write_minari,
)
from dstacks_jax.data.normalizers import (
    NORMALIZERS,
    CDFNormalizer,
    DataNormalizers,
    GaussianNormalizer,
    MinMaxNormalizer,
    Normalizer,
    data_normalizers_from_dict,
    data_normalizers_to_dict,
    fit_data_normalizers,
    fit_normalizer,
    normalizer_from_dict,
    normalizer_to_dict,
)
from dstacks_jax.data.windows import (
    Batch,
    WindowedDataset,
    make_batch_sampler,
    make_windowed_dataset,
    returns_to_go,
    sample_batch,
    start_return,
)

__all__ = [
    "NORMALIZERS", "Batch", "CDFNormalizer", "DataNormalizers", "DatasetError", "Episodes",
    "GaussianNormalizer", "MinMaxNormalizer", "Normalizer", "WindowedDataset", "check_dims",
    "concatenate_episodes", "data_normalizers_from_dict", "data_normalizers_to_dict",
    "fit_data_normalizers", "fit_normalizer", "load_episodes", "make_batch_sampler",
    "make_windowed_dataset", "normalizer_from_dict", "normalizer_to_dict", "read_d4rl_hdf5",
    "read_minari", "returns_to_go", "sample_batch", "split_by_episode", "start_return",
    "write_d4rl_hdf5", "write_minari",
]
