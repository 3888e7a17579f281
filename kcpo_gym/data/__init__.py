"""Expert datasets: the HDF5 schema, reader/writer, registry, verified download and cache.

```python
import kcpo_gym.data as kd
ds = kd.load("pendulum/boxddp-T10-v0")   # cache -> shipped datasets/ -> remote -> generate=True
ds.path, ds.metadata, ds["train"]["u"]   # pathlib.Path, dict, numpy array [N, T, m]
kd.download("pendulum/boxddp-T10-v0", remote="https://...")  # -> Path in $KCPO_GYM_HOME/datasets
kd.list_datasets()                       # ids in datasets/manifest.json
kd.shipped_datasets()                    # those whose file ships in the package (not T=20)
kd.open_dataset("any/file.h5")           # the same object, from any file; verifies the format
kd.write_dataset(path, {"train": {...}}, {"dataset_id": ..., ...})   # atomic, validated
```

Modules: :mod:`~kcpo_gym.data.schema` (the one definition of the file layout),
:mod:`~kcpo_gym.data.dataset` (reader/writer), :mod:`~kcpo_gym.data.manifest` (manifest format),
:mod:`~kcpo_gym.data.registry` (resolution, cache, generator hook), :mod:`~kcpo_gym.data.download`
(resumable verified downloads), :mod:`~kcpo_gym.data.verify` (checks and regeneration),
:mod:`~kcpo_gym.data.cli` (``kcpo-gym datasets``).
"""

from .dataset import Dataset, Split, open_dataset, write_dataset
from .errors import (
    ChecksumError,
    DatasetFormatError,
    DatasetNotFoundError,
    DownloadError,
    GeneratorUnavailableError,
    ManifestError,
)
from .registry import (
    cache_dir,
    download,
    generate,
    get_entry,
    get_manifest,
    list_datasets,
    load,
    set_generator,
    shipped_datasets,
)
from .schema import FORMAT, FORMAT_VERSION, SPLITS

__all__ = [
    "load",
    "download",
    "list_datasets",
    "shipped_datasets",
    "open_dataset",
    "write_dataset",
    "Dataset",
    "Split",
    "ChecksumError",
    "DatasetFormatError",
    "DatasetNotFoundError",
    "DownloadError",
    "GeneratorUnavailableError",
    "ManifestError",
    "generate",
    "set_generator",
    "get_entry",
    "get_manifest",
    "cache_dir",
    "FORMAT",
    "FORMAT_VERSION",
    "SPLITS",
]
