"""Episode datasets (research side): the HDF5 episode format, splits and training windows."""
