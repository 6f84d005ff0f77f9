# Where runs write (outputs/<task_name>/runs/<time>) and how the console reads: one handler per line (Lightning's
# loggers propagate to it), the message alone on the console, time and logger name in the run's log file.
run:
  dir: ${paths.log_dir}/${task_name}/runs/${now:%Y-%m-%d_%H-%M-%S}
sweep:
  dir: ${paths.log_dir}/${task_name}/multiruns/${now:%Y-%m-%d_%H-%M-%S}
  subdir: ${hydra.job.num}
job:
  chdir: false
job_logging:
  formatters:
    message: {format: "%(message)s"}
  handlers:
    console: {formatter: message}
  root:
    level: INFO
  loggers:
    lightning: {handlers: [], propagate: true}
    lightning.pytorch: {handlers: [], propagate: true}
    lightning.fabric: {handlers: [], propagate: true}
    timm: {level: WARNING}          # "Loading pretrained weights from file ..." for every stage
    matplotlib: {level: WARNING}
