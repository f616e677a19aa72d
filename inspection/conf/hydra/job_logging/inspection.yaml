# Hydra's console + job log file, for our own loggers only: third-party libraries speak at WARNING and above
# (the ONNX exporter's INFO lines stay out of the console and the log).
version: 1
formatters:
  simple:
    format: '[%(asctime)s][%(name)s][%(levelname)s] - %(message)s'
handlers:
  console:
    class: logging.StreamHandler
    formatter: simple
    stream: ext://sys.stdout
  file:
    class: logging.FileHandler
    formatter: simple
    filename: ${hydra.runtime.output_dir}/${hydra.job.name}.log
root:
  level: WARNING
  handlers: [console, file]
loggers:
  inspection:
    level: INFO
  __main__:
    level: INFO
  submitit:   # a Slurm job's own lines (signals, requeue), once each in our format, not also through its handler
    level: INFO
    handlers: [console, file]
    propagate: false
disable_existing_loggers: false
