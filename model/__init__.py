"""stylespeaker.model"""
