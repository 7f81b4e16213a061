# Built-in plugins. Each module listed under `modules` is registered with the plugin manager exactly as a
# third-party entry point would be, so built-ins walk the same path as outside code.
modules:
  - dextele_plugins.robots
  - dextele_plugins.vlm_backends.openai_compat
  - dextele_plugins.vlm_backends.ollama
  - dextele_plugins.vlm_backends.catalog
  - dextele.retarget.ik
  - dextele.retarget.builtin
  - dextele.motion.builtin_readers
  - dextele_plugins.grasp_policies.baselines
  - dextele_plugins.grasp_policies.mpc_rf
  - dextele_plugins.grasp_policies.mpc_casadi

# Which built-in robot folders (under plugins/robots/) load.
robots: [yumi, unitree-h1, rmc-da]

# Defaults used when a command is not told otherwise.
defaults:
  robot: yumi
  retarget_method: sag-gcn
  # The method that needs no trained model: teleop falls back to it (with a warning) when the chosen method
  # cannot be built for a robot, and `dextele bench retarget` reports stream speeds relative to it.
  retarget_baseline: ik
  grasp_policy: mpc-rf
  vlm_backend: catalog

# VLM backends (dextele/vlm/config.py). The backend used when none is named is `defaults.vlm_backend`
# above, overridden by DEXTELE_VLM_BACKEND and --backend. Per-backend options below are overridden by
# DEXTELE_VLM_<OPTION> (DEXTELE_VLM_BASE_URL, DEXTELE_VLM_MODEL, DEXTELE_VLM_API_KEY_ENV, ...) and by CLI
# flags. api_key_env is the NAME of the variable holding the key; keys never go in this file.
vlm:
  backends:
    openai:                     # OpenAI; for Doubao on Volcengine Ark as in the paper use
      base_url: https://api.openai.com/v1   # https://ark.cn-beijing.volces.com/api/v3
      model: gpt-4o-mini                    # doubao-seed-1-6-vision-250815
      api_key_env: OPENAI_API_KEY           # ARK_API_KEY
      timeout_s: 30
      retries: 2
    ollama:
      base_url: http://127.0.0.1:11434
      model: qwen2.5vl:7b
      timeout_s: 120
      retries: 1
    catalog: {}                 # catalog: PATH.yaml replaces the built-in object catalog
