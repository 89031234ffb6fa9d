"""stylespeaker.adapt"""
