# Prometheus scrape configuration for one study on one machine. The ports are the ones the
# README's commands give: `blendlab learner --metrics 127.0.0.1:9464`,
# `blendlab station --metrics 127.0.0.1:9465`, `blendlab perceive --metrics 127.0.0.1:9466`
# (and `blendlab study run|demo --metrics ...` serves everything of an in-process study).
# Across machines, list each machine's address under its job.
global:
  scrape_interval: 5s
  evaluation_interval: 5s

scrape_configs:
  - job_name: blendlab-learner
    static_configs:
      - targets: ["127.0.0.1:9464"]
  - job_name: blendlab-stations
    static_configs:
      - targets: ["127.0.0.1:9465"]
  - job_name: blendlab-perception
    static_configs:
      - targets: ["127.0.0.1:9466"]
