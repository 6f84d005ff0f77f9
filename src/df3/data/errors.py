"""The error every reader of files on disk raises (the Cityscapes layout, the synthetic world, videos, depth and
normals): a dataset that does not match what df3 expects, named with the file and why."""


class DatasetError(ValueError):
    """A dataset on disk does not match what the reader expects; the message names the file and why."""
