"""uw_addon.enhance and its operators."""
