# Import a trajectory another system wrote: TUM text, Redwood .log or a ScanNet pose/ folder.
method: file
path: ???
max_difference_s: 0.02  # timestamp association tolerance (TUM files)
