"""Entry point of the `metric-submap` dataparser (group `nerfstudio.dataparser_configs`).

Kept in its own module importing no nerfstudio datamanager: nerfstudio loads it while
`nerfstudio.configs.dataparser_configs` is half-initialised, and a datamanager import from here
would be an import cycle."""

from nerfstudio.plugins.registry_dataparser import DataParserSpecification

from regsplatfacto.data.dataparser import MetricSubmapDataParserConfig

metric_submap = DataParserSpecification(
    config=MetricSubmapDataParserConfig(),
    description="metric submap (keyframes, metric poses, aggregated LiDAR): no re-orientation, centring or scaling",
)
