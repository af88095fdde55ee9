root: ${semrecon_root:}
store: ${paths.root}/artifacts   # local path or fsspec URL (s3://bucket/semrecon, memory://x)
outputs: ${paths.root}/outputs
