"""Dataset conversion and labelling: UniVTAC HDF5 import, contact labels from tactile images."""
