root_dir: ${oc.env:PROJECT_ROOT,.}
# parsed datasets are cached here (keyed by the source files and config)
cache_dir: ${oc.env:ADVDO_CACHE_DIR,${paths.root_dir}/.cache}
output_dir: ${hydra:runtime.output_dir}
