"""Placeholder `habitat_sim` (see ../habitat_placeholders.py): names only, never used at run time."""
import habitat_placeholders

habitat_placeholders.install(__name__)
