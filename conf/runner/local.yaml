orchestrator: prefect   # prefect | none (plain calls, same steps and cache)
progress: true
prefect_api_url: null   # a standing Prefect server, e.g. http://127.0.0.1:4200/api; null = ephemeral
report: true            # write report.html (metrics, step times, mask thumbnails, mesh rendering) per run
