"""Post-flight pipeline: flight record in, metric gravity-aligned map products out."""

# Python's zlib extension must be loaded before pycolmap: pycolmap's wheel bundles its own libz, and a
# zlib extension loaded after it binds to that copy, after which np.savez_compressed (dem.npz) hangs
# or aborts with "double free or corruption". Every pipeline module is imported through this package.
import zlib  # noqa: F401
