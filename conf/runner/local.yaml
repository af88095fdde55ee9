orchestrator: prefect   # prefect | none (plain calls, same steps and cache)
progress: true
prefect_api_url: null   # a standing Prefect server, e.g. http://127.0.0.1:4200/api; null = ephemeral
report: true            # write report.html (metrics, step times, mask thumbnails, mesh rendering) per run
frame_progress: auto    # frames within steps: bar (tqdm) | log (lines "[room0000] tsdf 120/300 frames") | auto:
                        # bars in this process, log lines in a batch's process / Dask workers (sent to the driver)
progress_log_s: 10      # log mode: at most one line per step per this many seconds (0: every frame)
