"""zarr v3 stores: the capture store and the BTF store (layouts in docs/stores.md)."""

import zarr

# zarr.json without indentation: a BTF store's metadata is read by every renderer and counts in its bytes
# (the root's consolidated metadata went from 67 to 38 kB); `python -m json.tool zarr.json` to read one
zarr.config.set({"json_indent": None})
