"""English colour names the listener may never have read, by the palette colour they mean.

The listener learns words from the generated instructions only, so a word the generator
never wrote is UNK plus its letter trigrams, and trigrams say nothing about "crimson"
being red. People use many more colour names than any generator lists; this table is
plain English knowledge (what each name means, not how it is rendered), and a word the
listener did not learn reads as its palette colour's word (`Vocabulary.aliases`). Words
the listener learnt keep their own vectors, so the generator's shades never come here.

Names that sit between two palette colours go to the one most people would pick for an
object of that colour: teal and turquoise to blue, beige and khaki to brown, coral and
peach to orange, magenta and fuchsia to pink.
"""

from __future__ import annotations

_BY_COLOUR: dict[str, tuple[str, ...]] = {
    "red": ("crimson", "scarlet", "vermilion", "vermillion", "ruby", "cherry", "maroon",
            "burgundy", "wine", "claret", "cardinal", "carmine", "cerise", "blood",
            "tomato", "firebrick", "oxblood", "garnet", "raspberry", "strawberry",
            "reddish", "redish", "rouge", "poppy"),
    "orange": ("tangerine", "amber", "apricot", "peach", "peachy", "coral", "pumpkin",
               "carrot", "copper", "coppery", "marigold", "mandarin", "persimmon",
               "orangey", "orangy", "orangish", "clementine", "papaya"),
    "yellow": ("gold", "golden", "lemon", "lemony", "canary", "mustard", "saffron",
               "butter", "buttery", "buttercup", "sunflower", "banana", "blonde", "blond",
               "straw", "ochre", "ocher", "yellowish", "yellowy", "daffodil", "honey"),
    "green": ("emerald", "jade", "lime", "olive", "mint", "minty", "sage", "forest",
              "chartreuse", "pistachio", "avocado", "moss", "mossy", "seafoam", "pine",
              "greenish", "greeny", "leafy", "grassy", "basil", "fern", "shamrock"),
    "blue": ("navy", "azure", "cobalt", "sapphire", "cerulean", "cyan", "aqua",
             "turquoise", "teal", "indigo", "ultramarine", "denim", "sky", "cornflower",
             "royal", "periwinkle", "bluish", "blueish", "bluey", "prussian"),
    "purple": ("violet", "lilac", "lavender", "mauve", "plum", "orchid", "amethyst",
               "grape", "aubergine", "eggplant", "mulberry", "heliotrope", "purplish",
               "purpley", "byzantium", "wisteria"),
    "pink": ("rose", "rosy", "salmon", "blush", "fuchsia", "magenta", "bubblegum",
             "flamingo", "pinkish", "pinky", "carnation", "watermelon"),
    "brown": ("chocolate", "chestnut", "tan", "beige", "caramel", "coffee", "mocha",
              "espresso", "cinnamon", "mahogany", "walnut", "hazel", "umber", "sienna",
              "bronze", "rust", "rusty", "khaki", "camel", "taupe", "cocoa", "russet",
              "tawny", "auburn", "sepia", "toffee", "brownish", "chocolatey", "nutmeg"),
    "black": ("jet", "ebony", "onyx", "coal", "charcoal", "inky", "obsidian", "raven",
              "sable", "blackish", "pitch", "licorice", "liquorice"),
    "white": ("ivory", "cream", "creamy", "pearl", "pearly", "snow", "snowy", "alabaster",
              "eggshell", "ecru", "bone", "chalk", "chalky", "milk", "milky", "vanilla",
              "linen", "porcelain", "whitish", "offwhite", "coconut"),
    "gray": ("grey", "slate", "silver", "silvery", "ash", "ashen", "ashy", "pewter",
             "gunmetal", "graphite", "steel", "steely", "smoke", "smoky", "smokey",
             "stone", "dove", "platinum", "concrete", "cement", "grayish", "greyish",
             "metallic", "chrome", "nickel", "aluminium", "aluminum"),
}

COLOUR_NAMES: dict[str, str] = {
    name: colour for colour, names in _BY_COLOUR.items() for name in names
}


def colour_alias(word: str) -> str | None:
    """The palette colour a lowercase colour name means ("crimson" -> "red"), also for
    its -ish form ("crimsonish"), or None for a word that is not a colour name."""
    if word in COLOUR_NAMES:
        return COLOUR_NAMES[word]
    if word.endswith("ish") and len(word) > 5:
        return COLOUR_NAMES.get(word[:-3]) or COLOUR_NAMES.get(word[:-4])
    return None
