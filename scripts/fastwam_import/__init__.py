"""The pieces of scripts/import-fastwam, the converter of the released FastWAM checkpoints (docs/import-fastwam.md).

One idea per module:
  common.py          the refusal type and the progress log
  checkpoint.py      loading the upstream .pt (weights_only) and validating its top level (spec 1.2)
  architecture.py    the released architectures (spec 2), a run's config.yaml (spec 4.2 step 3), the expected
                     tensors and the cross-check of every dimension the tensors imply
  stats.py           the dataset_stats.json translation into the engine's mean/std form (spec 1.3, 4.3)
  safetensors_out.py the streaming safetensors writer and the HF shard plan
  output.py          atomic output (a temporary sibling renamed into place) and the --force rule
  text_cache.py      the `text` subcommand: a training text cache into the engine's `text` input (spec 1.4)
  vae.py             the Wan2.2 VAE: config.json's observation.encoder / latent_mean / latent_std, and the `vae`
                     subcommand (Wan2.2_VAE.pth into the encoder safetensors `wam convert --vae` reads)
  wam_check.py       finding `wam` and running `wam inspect` on the result

"spec" is ../shared/specs/fastwam-release.md (upstream FastWAM at 45d8e14).
"""
