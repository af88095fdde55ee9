orchestrator: prefect   # prefect | none (plain calls, same steps and cache)
progress: true
