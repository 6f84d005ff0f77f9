# Relative paths resolve against the directory df3 is started from.
log_dir: outputs
data_dir: ${oc.env:DF3_DATA_DIR,data}
cityscapes_root: ${oc.env:CITYSCAPES_ROOT,/data/cityscapes}
output_dir: ${hydra:runtime.output_dir}
