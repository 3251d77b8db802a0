"""English colour names the listener may never have read, by the palette colour they mean.

The listener learns words from the generated instructions only, so a word the generator
never wrote is UNK plus its letter trigrams, and trigrams say nothing about "crimson"
being red. People use many more colour names than any generator lists; this table is
plain English knowledge (what each name means, not how it is rendered), and a word the
listener did not learn reads as its palette colour's word (`Vocabulary.aliases`). Words
the listener learnt keep their own vectors, so the generator's shades never come here.

Names that sit between two palette colours go to the one most people would pick for an
object of that colour: teal and turquoise to blue, beige and khaki to brown, coral and
peach to orange, magenta and fuchsia to pink. Names that are also materials, finishes or
things in a box ("aluminium", "wine", "milk", "pine", "stone", "metallic") are left out:
in "the aluminium can" or "the wine bottle" they say what the object is, not its colour.
"""

from __future__ import annotations

_BY_COLOUR: dict[str, tuple[str, ...]] = {
    "red": ("crimson", "scarlet", "vermilion", "vermillion", "ruby", "cherry", "maroon", "burgundy",
            "claret", "cardinal", "carmine", "cerise", "firebrick", "oxblood", "garnet", "reddish",
            "redish", "rouge", "poppy"),
    "orange": ("tangerine", "amber", "apricot", "peach", "peachy", "coral", "copper", "coppery",
               "marigold", "persimmon", "orangey", "orangy", "orangish"),
    "yellow": ("gold", "golden", "lemon", "lemony", "canary", "mustard", "saffron", "buttery",
               "buttercup", "sunflower", "blonde", "blond", "ochre", "ocher", "yellowish",
               "yellowy", "daffodil"),
    "green": ("emerald", "jade", "lime", "olive", "mint", "minty", "sage", "forest", "chartreuse",
              "moss", "mossy", "seafoam", "greenish", "greeny", "leafy", "grassy", "shamrock"),
    "blue": ("navy", "azure", "cobalt", "sapphire", "cerulean", "cyan", "aqua", "turquoise", "teal",
             "indigo", "ultramarine", "denim", "sky", "cornflower", "royal", "periwinkle", "bluish",
             "blueish", "bluey", "prussian"),
    "purple": ("violet", "lilac", "lavender", "mauve", "plum", "orchid", "amethyst", "grape",
               "aubergine", "eggplant", "mulberry", "heliotrope", "purplish", "purpley",
               "byzantium", "wisteria"),
    "pink": ("rose", "rosy", "salmon", "blush", "fuchsia", "magenta", "bubblegum", "flamingo",
             "pinkish", "pinky", "carnation"),
    "brown": ("chocolate", "chestnut", "tan", "beige", "caramel", "mocha", "cinnamon", "mahogany",
              "walnut", "hazel", "umber", "sienna", "bronze", "rust", "rusty", "khaki", "camel",
              "taupe", "russet", "tawny", "auburn", "sepia", "toffee", "brownish", "chocolatey",
              "nutmeg"),
    "black": ("jet", "ebony", "onyx", "charcoal", "inky", "obsidian", "raven", "sable", "blackish",
              "pitch"),
    "white": ("ivory", "cream", "creamy", "pearl", "pearly", "snow", "snowy", "alabaster",
              "eggshell", "ecru", "milky", "whitish", "offwhite"),
    "gray": ("grey", "slate", "silver", "silvery", "ashen", "ashy", "pewter", "gunmetal",
             "graphite", "steel", "steely", "smoky", "smokey", "platinum", "grayish", "greyish"),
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
