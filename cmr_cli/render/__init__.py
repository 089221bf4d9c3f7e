from .raster import RasterSettings, Fragments, rasterize, rasterize_dense
