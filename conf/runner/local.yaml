orchestrator: prefect   # prefect | none (plain calls, same steps and cache)
progress: true
prefect_api_url: null   # a standing Prefect server, e.g. http://127.0.0.1:4200/api; null = ephemeral
report: true            # write report.html (metrics, step times, mask thumbnails, mesh rendering) per run
frame_progress: auto    # frames within steps: bar (tqdm) | log (lines "[room0000] tsdf 120/300 frames") | auto:
                        # bars in this process, log lines in a batch's process / Dask workers (sent to the driver)
progress_log_s: 10      # log mode: at most one line per step per this many seconds (0: every frame)
live_mapping: auto      # TSDF fused while the pose step tracks (the paper's mapping thread): process (a child fed
                        # through shared memory: imports Open3D first, no GIL shared) | thread | off | auto (process for
                        # live_mapping_process_min_frames or more where one may start, else thread; off with loop closure)
live_mapping_process_min_frames: 300
live_mapping_slots: 8   # frames the fusion may lag behind the tracker (640x480: 2.1 MB of shared memory each)
