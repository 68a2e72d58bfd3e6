"""The torch side: body models, the HOI-TG network, losses, data, training and export."""
