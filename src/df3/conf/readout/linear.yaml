# Depth and normals read out of L1 tokens: the frozen terminal blocks, then one linear layer per patch and task
# (df3.dense_readout.DenseReadout; docs/segmenter.md, *Depth and normals*). stage=readout trains it.
_target_: df3.dense_readout.DenseReadout
tasks: [depth, normals]   # some of depth, normals: what the read-out reads (and data.targets loads to train it)
depth_bins: 256           # classification over bins, read as the softmax-weighted mean of their centres
min_depth: 0.5            # m: the first bin's centre
max_depth: 80.0           # m: the last bin's centre = the depth cap the labels and metrics use
