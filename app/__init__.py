"""The viser surgical console (issue: the console). Not built yet: `rvc render` stands in."""
