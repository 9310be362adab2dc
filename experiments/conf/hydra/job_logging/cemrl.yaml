# Messages on stderr (the progress bar's stream), plain; the run's log file gets timestamps.
version: 1
formatters:
  plain:
    format: "%(message)s"
  stamped:
    format: "[%(asctime)s][%(levelname)s] %(message)s"
handlers:
  console:
    class: logging.StreamHandler
    formatter: plain
    stream: ext://sys.stderr
  file:
    class: logging.FileHandler
    formatter: stamped
    filename: ${hydra.runtime.output_dir}/${hydra.job.name}.log
root:
  level: INFO
  handlers: [console, file]
loggers:
  absl: {level: WARNING}
  jax: {level: WARNING}
  orbax: {level: WARNING}
disable_existing_loggers: false
