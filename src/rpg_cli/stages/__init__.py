"""The pipeline's stages, one module each: `inputs(params)`, `params(params, ctx)`, `weights(params, ctx)`,
`run(ctx, inputs, params) -> StageOutput`. The order lives in `rpg_cli.pipeline`."""
