"""The frame table of a LeRobot v3.0 dataset (``data/chunk-*/file-*.parquet``), written episode by episode.

Rows go through one pyarrow ``ParquetWriter`` per file, in LeRobot's own schema
(``get_hf_features_from_features``) and with the compression LeRobot uses, so the table equals
the one ``LeRobotDataset.save_episode`` writes. A new file (next chunk/file index) starts at an
episode boundary once the current one would pass ``data_files_size_in_mb``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np


class FrameTableWriter:
    def __init__(self, root: Path, features: dict, path_template: str, chunks_size: int, max_mb: float):
        from lerobot.datasets.feature_utils import get_hf_features_from_features

        self.root, self.template, self.chunks_size = Path(root), path_template, chunks_size
        self.max_bytes = max_mb * 1024 * 1024
        self.schema = get_hf_features_from_features(features).arrow_schema
        self.chunk, self.file, self._bytes = 0, 0, 0
        self._pq = None

    def table(self, cols: dict[str, np.ndarray]):
        """An episode's columns as a pyarrow table in the dataset's schema."""
        import pyarrow as pa

        arrays = []
        for fld in self.schema:
            x = np.asarray(cols[fld.name])
            if x.ndim == 2 and not (pa.types.is_list(fld.type) or pa.types.is_fixed_size_list(fld.type)):
                x = x.reshape(-1)  # (T, 1) feature stored as a scalar column
            if x.ndim == 2:
                arr = pa.FixedSizeListArray.from_arrays(pa.array(x.reshape(-1)), x.shape[1]).cast(fld.type)
            else:
                arr = pa.array(x, type=fld.type)
            arrays.append(arr)
        return pa.Table.from_arrays(arrays, schema=self.schema)

    def write(self, cols: dict[str, np.ndarray]) -> dict:
        """Append one episode's rows; returns the chunk/file index they went to (episode metadata)."""
        import pyarrow.parquet as pq
        from lerobot.datasets.utils import update_chunk_file_indices

        table = self.table(cols)
        if self._pq is not None and self._bytes + table.nbytes >= self.max_bytes:
            self.close()
            self.chunk, self.file = update_chunk_file_indices(self.chunk, self.file, self.chunks_size)
        if self._pq is None:
            path = self.root / self.template.format(chunk_index=self.chunk, file_index=self.file)
            path.parent.mkdir(parents=True, exist_ok=True)
            self._pq = pq.ParquetWriter(path, schema=table.schema, compression="snappy", use_dictionary=True)
        self._pq.write_table(table)
        self._bytes += table.nbytes
        return {"data/chunk_index": self.chunk, "data/file_index": self.file}

    def close(self) -> None:
        if self._pq is not None:
            self._pq.close()
        self._pq, self._bytes = None, 0
