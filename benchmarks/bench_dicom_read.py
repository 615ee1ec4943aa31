"""Read time of a 512x512 uncompressed CT slice: ctbot read_slice vs plain pydicom."""
import os, tempfile, timeit
import numpy as np, pydicom
from pydicom.data import get_testdata_file
from ctbot.imaging.dicom import read_slice
ds = pydicom.dcmread(get_testdata_file("CT_small.dcm", download=False))
big = np.tile(ds.pixel_array, (4, 4)).astype(np.int16)
ds.Rows, ds.Columns = 512, 512
ds.PixelData = big.tobytes()
p = os.path.join(tempfile.mkdtemp(), "ct512.dcm")
for bs in (16, 12):
    ds.BitsStored, ds.HighBit = bs, bs - 1
    ds.save_as(p)
    def best(f, n=100, r=15):
        return min(timeit.repeat(f, number=n, repeat=r)) / n * 1e3
    ours = best(lambda: read_slice(p))
    base = best(lambda: pydicom.dcmread(p).pixel_array)
    base_f = best(lambda: (lambda d: d.pixel_array.astype(np.float32) * np.float32(d.RescaleSlope) + np.float32(d.RescaleIntercept))(pydicom.dcmread(p)))
    print(f"BitsStored {bs}: ctbot read_slice {ours:.2f} ms | pydicom dcmread+pixel_array {base:.2f} ms | "
          f"+ float32 rescale {base_f:.2f} ms")
