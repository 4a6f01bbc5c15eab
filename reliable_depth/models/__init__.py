"""Models: splatfacto-masked and mipnerf360-masked, with the evaluation pieces they share."""
